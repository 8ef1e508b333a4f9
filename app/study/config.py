"""The study configuration: the participant-facing texts, the settings (``Setting``,
``StudyConfig``), their checks and the doc table of docs/admin-api.md."""

from __future__ import annotations

import json
from dataclasses import MISSING, dataclass, field, fields, replace
from urllib.parse import urlsplit

from app.core.acquisition import METHODS, TARGETS, AlphaTargeting, Screening
from app.core.model import ModelSpec, transition_prior
from app.core.stopping import StoppingRule
from app.driving.world import INSTRUCTIONS as DRIVING_INSTRUCTIONS
from app.study.errors import FieldError, InvalidFieldsError
from app.study.models import Participant, Study

CONFIG_VERSION = 1
CONSENT_TEXT = (
    "You are invited to take part in a research study on how people judge driving. You will "
    "watch short animations of a car on a road and say which of two continuations you prefer, "
    "then rate a few more. It takes about {minutes} minutes. Your answers are stored without your "
    "name; you may stop at any time. Do you agree to take part?"
)
# Participant-facing texts of issue 12 (app.study.session.recruitment); {minutes} in the
# consent text is filled with the time estimate.
PUBLIC_TITLE = "How people judge driving"
PAUSED_TEXT = (
    "This study is paused and is not taking new participants right now. Please come back later."
)
CLOSED_TEXT = (
    "This study has closed. Please return it on the site you came from (e.g. Prolific), "
    "or contact the researchers."
)
FULL_TEXT = (
    "This study has all the participants it needs and is not taking new ones. Thank you for "
    "your interest; please return it on the site you came from (e.g. Prolific)."
)
TIMED_OUT_TEXT = (
    "The time for this study has run out, so your session has ended. Please return it on the "
    "site you came from (e.g. Prolific), or contact the researchers."
)
INSTRUCTIONS_TEXT = DRIVING_INSTRUCTIONS  # the default database's world (issue 30)
SCREENED_OUT_TEXT = (
    "Thank you for your time. Your answers to a check question mean this study is not a good "
    "fit, so it ends here."
)  # what to do next on the recruiter's site follows it (recruitment.screened_out_instruction)
ACQUISITIONS = METHODS  # the core's list: one list of acquisitions
TRANSITION_KINDS = ("uniform", "identity", "band")  # or a k×k matrix
MAX_TEXT = 20_000
AUTO_PRACTICE = -1  # practice_query: chosen when the study is saved (admin, issue 27)
# The kinds of setting: how it is checked, typed in the API and shown on the form.
KINDS = (
    "int",  # an integer within [low, high] (high None: no upper bound), a multiple_of
    "text",  # a non-empty text of at most high characters
    "optional_text",  # a text of at most high characters, or null
    "choice",  # one of choices
    "transition_prior",  # one of choices, or a k×k matrix of numbers
    "conditions",  # the between-subject conditions (their keys: the settings with override)
    "prior_from",  # {"study", "min_queries"} or a list of participant ids
    "internal",  # derived when the study is saved; not a researcher's input
)


@dataclass(frozen=True)
class Setting:
    """The one declaration of a study setting (``StudyConfig.settings()``): its default, a
    line of help, its kind and bounds, whether a condition may override it, and its form field
    (``group``: the fieldset; ``rows``: a text area's height; empty group: not on the form)."""

    kind: str
    help: str
    label: str = ""
    group: str = ""
    low: int | None = None
    high: int | None = None
    multiple_of: int | None = None
    choices: tuple[str, ...] = ()
    override: bool = False
    short: str = ""  # the column of a condition override
    rows: int = 0
    name: str = ""
    default: object = None
    # what a stored configuration without this key ran as (the setting came later); None: its
    # default
    legacy: object = None

    @property
    def editable(self) -> bool:
        """Whether a researcher sets it (the API and the form): every kind but internal."""
        return self.kind != "internal"

    def bounds(self) -> str:
        """The bounds in words, as the checks and the doc table say them."""
        if self.kind == "int":
            step = f"multiple of {self.multiple_of}, " if self.multiple_of else ""
            top = "" if self.high is None else str(self.high)
            return f"{step}{self.low}..{top}" if top else f"{step}≥ {self.low}"
        if self.kind in ("text", "optional_text"):
            return f"≤ {self.high} characters"
        if self.kind in ("choice", "transition_prior"):
            return ", ".join(self.choices) + (" or a k×k matrix" * (self.kind != "choice"))
        return ""


def setting(default: object = None, *, factory: object = None, **declared: object) -> object:
    """A StudyConfig field with its declaration (``Setting``) in the field's metadata."""
    meta = {"setting": Setting(**declared)}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class StudyConfig:
    """What a study runs: the model (k, s, G), the flow, the sampler and the texts.

    Each field is declared once, here (``setting``): the checks (``check_config``), the admin
    API's schema (``app.web.admin.schemas``), the dashboard form (``app.web.admin.forms``,
    ``templates/admin/study_form.html``) and the table in docs/admin-api.md come from it.
    """

    modes: int = setting(
        2, kind="int", low=1, high=6, group="model", label="Modes k",
        help="driving modes k learned",
    )  # fmt: skip
    subqueries: int = setting(
        2, kind="int", low=1, high=6, group="model", label="Sub-queries s",
        help="sub-queries s per query; must equal the query database's s",
    )  # fmt: skip
    transition_prior: str | list = setting(
        "uniform", kind="transition_prior", choices=TRANSITION_KINDS, group="model",
        label="Transition prior G",
        help="uniform (the paper's), identity, band, or a k×k row-stochastic matrix",
    )  # fmt: skip
    n_queries: int = setting(
        10, kind="int", low=1, high=1000, override=True, short="queries", group="flow",
        label="Hierarchical queries N", help="hierarchical queries each participant answers",
    )  # fmt: skip
    n_ratings: int = setting(
        3, kind="int", low=0, high=50, group="flow", label="Rating questions",
        help="validation items after learning (0 = none)",
    )  # fmt: skip
    acquisition: str = setting(
        "information", kind="choice", choices=ACQUISITIONS, override=True, short="acquisition",
        group="flow", label="Acquisition", help="how the next query is chosen",
    )  # fmt: skip
    # What the information gain is about (app.core.acquisition.AlphaTargeting; issue 29).
    selection_target: str = setting(
        "all", legacy="all", kind="choice", choices=TARGETS, override=True, short="target",
        group="flow", label="Selection target",
        help="information acquisition: what the next query is to be informative about: all "
        "(every parameter, the paper's), alpha (the mode dynamics α only), auto (α once w's "
        "mean posterior variance is below half α's), naming (every parameter plus the naming "
        "weight × the naming of the modes, once they are learned up to it and the posterior "
        "holds several namings); the first query (the shared prior) is always about all "
        "(docs/server.md)",
    )  # fmt: skip
    naming_weight: int = setting(
        3, kind="int", low=1, high=1000, override=True, short="naming weight", group="flow",
        label="Naming weight",
        help="selection target naming: the weight of I(answer; naming) added to I(answer; θ) "
        "(3: the best of 3, 10 and 30 with noisy users, docs/experiments/stopping.md)",
    )  # fmt: skip
    # The stopping rule (app.core.stopping; issue 29): off while both thresholds are 0.
    stop_information_millinats: int = setting(
        0, kind="int", low=0, high=10_000, override=True, short="stop info", group="flow",
        label="Stop below information (millinats)",
        help="end the learning phase once the best next query's expected information is below "
        "this many thousandths of a nat (information acquisition, selection target all: the "
        "selection's score); 0 = off; docs/experiments/stopping.md",
    )  # fmt: skip
    stop_alpha_sd_hundredths: int = setting(
        0, kind="int", low=0, high=10_000, override=True, short="stop α sd", group="flow",
        label="Stop below α sd (hundredths)",
        help="end the learning phase once the posterior sd of every α component (in the "
        "reported naming of the modes) is below this many hundredths; 0 = off",
    )  # fmt: skip
    stop_min_queries: int = setting(
        10, kind="int", low=1, high=1000, override=True, short="stop min", group="flow",
        label="Stop after at least (queries)",
        help="the stopping rule never ends the learning phase before this many answered "
        "queries; the hierarchical queries N are the most",
    )  # fmt: skip
    samples: int = setting(
        2000, kind="int", low=4, high=100_000, multiple_of=4, override=True, short="samples",
        group="flow", label="Posterior samples M",
        help="posterior samples M (SMC populations); 2000 learns α markedly better than 1000 "
        "for noisy participants in the driving world (docs/experiments/session.md)",
    )  # fmt: skip
    # A rating item shows ŵ_j and its perturbation for each of its modes, and one random
    # vector: 2 r + 1 clips for r modes (the paper's five for k = 2); 0 = every mode.
    rating_modes: int = setting(
        0, kind="int", low=0, group="flow", label="Modes per rating item",
        help="modes r whose clips (ŵ_j, perturbed) each rating item shows, 2 r + 1 clips; "
        "0 = all k (the paper's design); 1..k-1 = a subset, drawn per item from the "
        "participant's seed so their items cover the modes in turn",
    )  # fmt: skip
    planner_restarts: int = setting(
        2, kind="int", low=1, group="flow", label="Planner restarts",
        help="L-BFGS-B restarts per rating clip",
    )  # fmt: skip
    # Two-stage selection (app.core.acquisition.Screening): every query scored on this many
    # posterior draws, the best screen_candidates rescored on all samples; 0 = score everything.
    screen_particles: int = setting(
        128, legacy=0, kind="int", low=0, high=100_000, group="flow", label="Screening draws",
        help="posterior draws every query is first scored on (0 = score every query on all M; "
        "docs/server.md)",
    )  # fmt: skip
    screen_candidates: int = setting(
        256, kind="int", low=1, high=100_000, group="flow", label="Screening candidates",
        help="best screened queries rescored on all M",
    )  # fmt: skip
    # The first query is drawn (with the participant's seed) among this many best queries
    # under the shared prior, so participants do not all start with the same clip; 1 = the best.
    first_query_pool: int = setting(
        16, legacy=1, kind="int", low=1, high=1000, group="flow", label="First-query pool",
        help="the first query is drawn per participant among this many best under the shared "
        "prior (1 = the best, as configurations stored before this setting run); its rank is "
        "stored with the selection",
    )  # fmt: skip
    query_db: str = setting(
        "data/queries-s2-n10000-seed0.npz", kind="text", high=MAX_TEXT, group="flow",
        label="Query database (.npz path)",
        help="path (≤ 1024 characters) of an existing regular file holding a query database "
        "(its checksum is stored; docs/security.md)",
    )  # fmt: skip
    query_db_checksum: str = setting(
        "", kind="internal", help="the query database's checksum, stored when the study is saved"
    )
    query_db_features: int = setting(
        5, kind="internal", help="the query database's feature count d (its world's, issue 30; "
        "5 driving features), stored when the study is saved",
    )  # fmt: skip
    practice_query: int = setting(
        AUTO_PRACTICE, legacy=0, kind="int", low=AUTO_PRACTICE, group="flow",
        label="Practice query",
        help="database index of the practice question; -1 = chosen when the study is saved: the "
        "first query whose two options clearly differ (a lane change against keeping the "
        "lane, not two speeds)",
    )  # fmt: skip
    example_query: int = setting(
        1, kind="int", low=0, group="flow", label="Example query",
        help="database index of the instructions' example",
    )  # fmt: skip
    consent_title: str = setting(
        "Consent to take part", kind="text", high=MAX_TEXT, group="texts",
        label="Consent title", help="heading of the consent page",
    )  # fmt: skip
    consent_text: str = setting(
        CONSENT_TEXT, kind="text", high=MAX_TEXT, group="texts", rows=4, label="Consent text",
        help="the consent question",
    )  # fmt: skip
    instructions_text: str = setting(
        INSTRUCTIONS_TEXT, kind="text", high=MAX_TEXT, group="texts", rows=4,
        label="Instructions", help="shown with the example clip",
    )  # fmt: skip
    declined_text: str = setting(
        "Thank you. You chose not to take part.", kind="text",
        high=MAX_TEXT, group="texts", rows=2, label="Text after declining",
        help="shown after declining",
    )  # fmt: skip
    completion_code: str | None = setting(
        None, kind="optional_text", high=100, group="texts", label="Completion code",
        help="study-wide; empty = a random code per participant",
    )  # fmt: skip
    redirect_url: str | None = setting(
        None, kind="optional_text", high=2000, group="texts", label="Redirect URL",
        help="http(s) URL with a host (scheme in any case); {code} is filled in, e.g. "
        "https://app.prolific.com/submissions/complete?cc={code}",
    )  # fmt: skip
    # --- monitoring (issue 12: app.study.research.monitoring) ---
    stuck_minutes: int = setting(
        10, kind="int", low=1, high=1440, group="recruitment", label="Stuck after (minutes)",
        help="the monitoring page flags a participant as stuck after this many minutes without "
        "progress while their page still polls",
    )  # fmt: skip
    # --- recruitment and participant-facing texts (issue 12: app.study.session.recruitment) ---
    public_title: str = setting(
        PUBLIC_TITLE, kind="text", high=200, group="texts", label="Public title",
        help="the title participants see (pages, the participant API, the browser tab); the "
        "study's name is internal and never shown to them",
    )  # fmt: skip
    paused_text: str = setting(
        PAUSED_TEXT, kind="text", high=MAX_TEXT, group="texts", rows=2,
        label="Text while paused", help="shown to newcomers while the study is paused",
    )  # fmt: skip
    closed_text: str = setting(
        CLOSED_TEXT, kind="text", high=MAX_TEXT, group="texts", rows=2,
        label="Text once closed", help="shown to everyone once the study has closed",
    )  # fmt: skip
    full_text: str = setting(
        FULL_TEXT, kind="text", high=MAX_TEXT, group="texts", rows=2, label="Text when full",
        help="shown to newcomers once the target size or every quota is reached",
    )  # fmt: skip
    timed_out_text: str = setting(
        TIMED_OUT_TEXT, kind="text", high=MAX_TEXT, group="texts", rows=2,
        label="Text after the time limit", help="shown to a participant whose session timed out",
    )  # fmt: skip
    target_size: int = setting(
        0, kind="int", low=0, high=100_000, group="recruitment", label="Target sample size",
        help="real completions after which no newcomer is admitted (in-progress participants "
        "active in the last 30 min hold a place); 0 = no target",
    )  # fmt: skip
    quota: int = setting(
        0, kind="int", low=0, high=100_000, override=True, short="quota", group="recruitment",
        label="Quota per condition",
        help="real completions (and active participants) after which a condition takes no "
        "newcomer; 0 = none; each condition may set its own",
    )  # fmt: skip
    max_minutes: int = setting(
        120, legacy=0, kind="int", low=0, high=10_080, group="recruitment",
        label="Time limit (minutes)",
        help="minutes after joining after which an unfinished session is marked timed out "
        "(kept, excluded by default); 0 = no limit",
    )  # fmt: skip
    pilot_key: str = setting(
        "", kind="internal",
        help="the secret of the pilot link /s/{slug}?pilot=KEY, made when the study is created",
    )  # fmt: skip
    # --- end of recruitment settings ---
    # --- data quality: attention and comprehension checks, flags (issue 12: session.checks) ---
    attention_checks: int = setting(
        0, kind="int", low=0, high=10, group="quality", label="Attention checks",
        help="attention checks among the queries (0 = none): a sub-query whose one option "
        "drives onto the grey shoulder (over half the car past the solid white line), asked "
        "objectively; placed after query floor((i+1)·N/(c+1)), "
        "never before the first or after the last; never used for learning",
    )  # fmt: skip
    attention_fail: str = setting(
        "screen_out", kind="choice", choices=("screen_out", "flag"), group="quality",
        label="On a failed attention check",
        help="screen_out: the session ends with the screen-out code (excluded); flag: it "
        "goes on, flagged and excluded",
    )  # fmt: skip
    comprehension_check: str = setting(
        "off", kind="choice", choices=("off", "on"), group="quality",
        label="Comprehension check", help="multiple-choice questions about the task after "
        "the instructions (before the practice)",
    )  # fmt: skip
    comprehension_attempts: int = setting(
        2, kind="int", low=1, high=5, group="quality", label="Comprehension attempts",
        help="attempts at the comprehension questions (the instructions are shown again "
        "with a hint after a wrong answer)",
    )  # fmt: skip
    comprehension_fail: str = setting(
        "screen_out", kind="choice", choices=("screen_out", "flag"), group="quality",
        label="On a failed comprehension check",
        help="screen_out: the session ends with the screen-out code (excluded); flag: it "
        "goes on, flagged and excluded",
    )  # fmt: skip
    screened_out_text: str = setting(
        SCREENED_OUT_TEXT, kind="text", high=MAX_TEXT, group="texts", rows=3,
        label="Text when screened out",
        help="shown to a participant screened out by a check (with the screen-out code)",
    )  # fmt: skip
    screen_out_code: str | None = setting(
        None, kind="optional_text", high=100, group="texts", label="Screen-out code",
        help="the recruiter's screen-out (return) code shown when screened out",
    )  # fmt: skip
    screen_out_url: str | None = setting(
        None, kind="optional_text", high=2000, group="texts", label="Screen-out URL",
        help="http(s) URL with a host; {code} is filled in with the screen-out code, e.g. "
        "https://app.prolific.com/submissions/complete?cc={code}",
    )  # fmt: skip
    flag_same_side_share: int = setting(
        95, kind="int", low=50, high=100, group="quality", label="Same-side flag (%)",
        help="flag same_side when at least this percentage of the sub-query answers (6 or "
        "more) are on the same screen side",
    )  # fmt: skip
    flag_hidden_seconds: int = setting(
        30, kind="int", low=1, high=86_400, group="quality", label="Hidden-tab flag (s)",
        help="flag hidden_tab when the page was hidden longer than this in total during trials",
    )  # fmt: skip
    flags_exclude: str = setting(
        "no", kind="choice", choices=("no", "yes"), group="quality",
        label="Flags exclude",
        help="yes: a suspicious-pattern flag (same_side, too_fast, hidden_tab) also creates "
        "an exclusion; no: flags are only shown",
    )  # fmt: skip
    # --- end of data quality settings ---
    conditions: list = setting(
        factory=list, kind="conditions", group="conditions", label="Between-subject conditions",
        help='[{"name", and overrides of the settings a condition may override}], unique names',
    )  # fmt: skip
    # The prior's bound B on every ||w_j|| and ||α_j|| (app.core.priors): how sure an answer
    # or a mode switch the model can express on the standardised driving features.
    prior_bound: int = setting(
        5, legacy=1, kind="int", low=1, high=20, group="model", label="Prior norm bound B",
        help="the prior's bound B on every mode's ‖w_j‖ and ‖α_j‖ (1: the value this tool "
        "used before, kept by configurations stored before this setting; 5 learns "
        "consistent participants much faster, docs/core.md)",
    )  # fmt: skip
    # The SMC's mode-jump moves (app.core.samplers.mode_jump): the posterior keeps both
    # labellings of the modes where the answers allow both, instead of sticking to one.
    mode_jumps: str = setting(
        "yes", legacy="no", kind="choice", choices=("no", "yes"), group="model",
        label="Mode-jump moves",
        help="yes: every SMC move stage ends with one Metropolis step proposing to swap two "
        "modes (k = 2: also the swap reflected through the label order), so a participant's "
        "modes are not learned under each other's names; no: random-walk moves only (as "
        "configurations stored before this setting ran)",
    )  # fmt: skip
    # Answer models of app.core.model (issue 29): the weak answer "about the same" and a
    # lapse rate. Off / 0 (the defaults): the paper's model, as before these settings.
    weak_answers: str = setting(
        "off", kind="choice", choices=("off", "on"), override=True, short="weak",
        group="model", label='"About the same" answer',
        help='on: every sub-query also offers "About the same" (a weak preference with '
        "threshold δ = weak_threshold / 100; the query then continues with A or B drawn from "
        "the participant's seed, docs/core.md); off: A or B only",
    )  # fmt: skip
    weak_threshold: int = setting(
        75, kind="int", low=1, high=500, group="model", label="About-the-same threshold δ × 100",
        help="the perception threshold δ in hundredths: P(A) = σ(w·Δφ − δ), P(same) the rest; "
        "75 (δ = 0.75) has about a quarter of answers 'same' in simulation",
    )  # fmt: skip
    lapse: int = setting(
        0, kind="int", low=0, high=50, group="model", label="Lapse rate ε (%)",
        help="the model's lapse rate in percent: each answer is taken as random with this "
        "probability, P = (1 − ε)·p + ε/n (0: the paper's model)",
    )  # fmt: skip
    prior_from: dict | list | None = setting(
        None, kind="prior_from", group="prior", label="Prior from study",
        help='{"study": slug, "min_queries": 50} or a list of participant ids',
    )  # fmt: skip
    prior: dict | None = setting(
        None, kind="internal", help="the Gaussian fitted from prior_from when the study is saved"
    )
    extra: dict = setting(
        factory=dict, kind="internal", help="keys of a stored configuration this version lacks"
    )

    @classmethod
    def settings(cls) -> dict[str, Setting]:
        """Every field's declaration, by name, in declaration order."""
        out = {}
        for f in fields(cls):
            default = f.default_factory() if f.default is MISSING else f.default
            out[f.name] = replace(f.metadata["setting"], name=f.name, default=default)
        return out

    def validate(self) -> StudyConfig:
        """Raise InvalidFieldsError listing every unusable value (not only the first); return
        self."""
        errors = config_errors(self)
        if not any(e.field == "conditions" for e in errors):
            errors += self._condition_errors(errors)
        if errors:
            raise InvalidFieldsError(errors)
        return self

    def _condition_errors(self, study_errors: list[FieldError]) -> list[FieldError]:
        """What each condition's overrides make unusable (beyond the study's own errors)."""
        out = []
        for condition in self.conditions:
            overrides = {k: v for k, v in condition.items() if k != "name"}
            for e in config_errors(replace(self, conditions=[], **overrides)):
                if e.field in overrides or e not in study_errors:
                    problem = f"condition {condition['name']!r}, {e.label}: {e.problem}"
                    out.append(field_error("conditions", problem))
        return out

    def for_condition(self, name: str | None) -> StudyConfig:
        """This config with the overrides of between-subject condition ``name`` applied."""
        for condition in self.conditions:
            if condition.get("name") == name:
                overrides = {k: v for k, v in condition.items() if k in CONDITION_OVERRIDES}
                return replace(self, **overrides)
        return self

    def model_spec(self) -> ModelSpec:
        """The ModelSpec of the study (d = its query database's features, 5 in driving), with
        its answer model (the weak answer's threshold and the lapse rate)."""
        G = transition_prior(self.transition_prior, self.modes)
        weak = self.weak_threshold / 100 if self.weak_answers == "on" else None
        spec = ModelSpec.create(self.modes, self.query_db_features, self.subqueries, G)
        return spec.with_answer_model(self.lapse / 100, weak)

    def screening(self) -> Screening | None:
        """The two-stage selection, or None to score every query on every sample."""
        if self.screen_particles <= 0:
            return None
        return Screening(self.screen_particles, self.screen_candidates)

    def targeting(self) -> AlphaTargeting:
        """What the information gain of the selection is about (``selection_target``)."""
        return AlphaTargeting(self.selection_target, naming_weight=float(self.naming_weight))

    def stopping(self) -> StoppingRule | None:
        """The stopping rule of the learning phase, or None when it is off."""
        rule = StoppingRule(
            self.stop_information_millinats / 1000,
            self.stop_alpha_sd_hundredths / 100,
            self.stop_min_queries,
        )
        return rule if rule.active else None

    def first_query_pool_size(self) -> int:
        """How many of the best queries under the shared prior the first query is drawn
        from (``first_query_pool``; 1 when unset)."""
        return int(self.first_query_pool or 1)

    @classmethod
    def from_json(cls, data: dict) -> StudyConfig:
        """Rebuild a config stored by ``asdict``; unknown keys are kept in ``extra``. A stored
        configuration (it has ``samples``) that lacks a setting with a ``legacy`` value runs
        as it ran before the setting existed."""
        stored = "samples" in data  # saved by an earlier version, not a partial new one
        legacy = {n: s.legacy for n, s in SETTINGS.items() if stored and s.legacy is not None}
        known = legacy | {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        extra = {k: v for k, v in data.items() if k not in cls.__dataclass_fields__}
        config = cls(**known)
        config.extra.update(extra)
        return config


SETTINGS = StudyConfig.settings()
EDITABLE = tuple(name for name, s in SETTINGS.items() if s.editable)
CONDITION_OVERRIDES = tuple(name for name, s in SETTINGS.items() if s.override)
INT_FIELDS = tuple(name for name, s in SETTINGS.items() if s.kind == "int")
TEXT_FIELDS = tuple(name for name, s in SETTINGS.items() if s.kind == "text")


LABELS = {"slug": "Slug", "name": "Name"}  # a study's inputs that are not settings


def label_of(name: str) -> str:
    """Return the label people know input ``name`` by (a setting's form label, else its name)."""
    s = SETTINGS.get(name)
    return (s.label if s is not None else LABELS.get(name, "")) or name


def field_error(name: str, problem: str, *, conflict: bool = False) -> FieldError:
    """Return a FieldError about input ``name``, labelled."""
    return FieldError(name, label_of(name), problem, conflict)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _int_problem(s: Setting, value: object) -> str | None:
    if not _is_int(value):
        return "must be a whole number"
    low, high = s.low if s.low is not None else value, s.high if s.high is not None else value
    if value < low or value > high or (s.multiple_of and value % s.multiple_of):
        return f"must be {_int_rule(s)}"
    return None


def _int_rule(s: Setting) -> str:
    step = f"a multiple of {s.multiple_of} " if s.multiple_of else ""
    if s.high is None:
        return f"{step or 'a whole number '}≥ {s.low}"
    return f"{step}between {s.low} and {s.high}"


def _text_problem(s: Setting, value: object) -> str | None:
    if s.kind == "optional_text" and value is None:
        return None
    if not isinstance(value, str):
        return "must be a text or empty" if s.kind == "optional_text" else "must be a text"
    if s.kind == "text" and not value.strip():
        return "must not be empty"
    if s.high is not None and len(value) > s.high:
        return f"must be at most {s.high} characters"
    return None


def _choice_problem(s: Setting, value: object) -> str | None:
    return None if value in s.choices else f"must be one of {', '.join(s.choices)}"


PROBLEMS = {"int": _int_problem, "text": _text_problem, "optional_text": _text_problem}
PROBLEMS["choice"] = _choice_problem


def _declared_errors(config: StudyConfig) -> list[FieldError]:
    """The errors every setting's declaration implies (kind and bounds), one per setting."""
    errors = []
    for name, s in SETTINGS.items():
        check = PROBLEMS.get(s.kind)
        problem = check(s, getattr(config, name)) if check else None
        if problem:
            errors.append(field_error(name, problem))
    return errors


# The checks across settings below run only on settings that passed their own (``bad``: the
# settings already in error), so every error found is reported, and each once.


def _rating_modes_errors(config: StudyConfig, bad: set[str]) -> list[FieldError]:
    if bad & {"modes", "rating_modes"} or config.rating_modes <= config.modes:
        return []
    problem = f"must be 0 (all) or at most k = {config.modes} (the number of modes)"
    return [field_error("rating_modes", problem)]


def _transition_prior_errors(config: StudyConfig, bad: set[str]) -> list[FieldError]:
    G = config.transition_prior

    def error(problem: str) -> list[FieldError]:
        return [field_error("transition_prior", problem)]

    if isinstance(G, str):
        if G not in TRANSITION_KINDS:
            return error("must be uniform, identity, band or a k×k matrix")
    else:
        ok = isinstance(G, list) and all(
            isinstance(row, list) and all(_is_int(x) or isinstance(x, float) for x in row)
            for row in G
        )
        if not ok or not G:
            return error("the matrix must be rows of numbers, one row per line")
        if any(len(row) != len(G[0]) for row in G):
            return error("the matrix rows must all have the same length")
    if "modes" in bad:
        return []
    try:
        transition_prior(G, config.modes)
    except ValueError as exc:
        return error(str(exc))
    return []


def _url_errors(config: StudyConfig, bad: set[str]) -> list[FieldError]:
    return [
        field_error(name, "must start with https:// or http:// and name a host")
        for name in ("redirect_url", "screen_out_url")
        if name not in bad and getattr(config, name) and not _is_web_url(getattr(config, name))
    ]


def _is_web_url(url: str) -> bool:
    # URL schemes are case-insensitive (RFC 3986 3.1): HTTPS://host is as good as https://host
    parts = urlsplit(url)
    return parts.scheme.lower() in ("http", "https") and bool(parts.netloc)


def _attention_errors(config: StudyConfig, bad: set[str]) -> list[FieldError]:
    if bad & {"attention_checks", "n_queries"} or not config.attention_checks:
        return []
    if config.n_queries >= 2:
        return []
    problem = f"need {label_of('n_queries')} of at least 2 (a check sits between two queries)"
    return [field_error("attention_checks", problem)]


def _selection_errors(config: StudyConfig, bad: set[str]) -> list[FieldError]:
    """A selection target and the information criterion of the stopping rule are about
    information gain; the stopping rule's minimum must leave room under N."""
    errors = []
    if "acquisition" not in bad and config.acquisition != "information":
        for name, off in (("selection_target", "all"), ("stop_information_millinats", 0)):
            if name not in bad and getattr(config, name) != off:
                problem = (
                    f"needs {label_of('acquisition')} information (it is about information gain)"
                )
                errors.append(field_error(name, problem))
    rule = {"stop_min_queries", "n_queries", "stop_information_millinats"}
    rule |= {"stop_alpha_sd_hundredths"}
    rule_on = config.stop_information_millinats or config.stop_alpha_sd_hundredths
    if rule_on and not bad & rule and config.stop_min_queries > config.n_queries:
        n = label_of("n_queries")
        problem = f"must be at most {n} ({config.n_queries}) when the stopping rule is on"
        errors.append(field_error("stop_min_queries", problem))
    return errors


def _condition_problems(conditions: object) -> list[str]:
    if not isinstance(conditions, list):
        return ["must be a list"]
    problems, names = [], []
    for condition in conditions:
        if not isinstance(condition, dict) or not isinstance(condition.get("name"), str):
            problems.append('each condition must be an object with a "name"')
            continue
        unknown = set(condition) - {"name", *CONDITION_OVERRIDES}
        if unknown:
            allowed = ", ".join(CONDITION_OVERRIDES)
            problems.append(f"condition keys {sorted(unknown)} unknown (allowed: {allowed})")
        if not condition["name"].strip() or len(condition["name"]) > 100:
            problems.append("a condition name must be 1-100 characters")
        names.append(condition["name"])
    if len(set(names)) != len(names):
        problems.append("condition names must be unique")
    return problems


def _conditions_errors(config: StudyConfig, bad: set[str]) -> list[FieldError]:
    return [field_error("conditions", p) for p in _condition_problems(config.conditions)]


def _prior_from_problem(source: object) -> str | None:
    if source is None:
        return None
    if isinstance(source, list):
        if not source or not all(isinstance(x, str) for x in source):
            return "as a list, must hold participant ids"
        return None
    if not isinstance(source, dict) or not isinstance(source.get("study"), str):
        return 'must be {"study": slug, "min_queries": n} or a list of participant ids'
    if set(source) - {"study", "min_queries"}:
        return 'takes only "study" and "min_queries"'
    if not _is_int(source.get("min_queries", 1)) or source.get("min_queries", 1) < 1:
        return "the minimum number of queries must be a whole number ≥ 1"
    return None


def _prior_from_errors(config: StudyConfig, bad: set[str]) -> list[FieldError]:
    problem = _prior_from_problem(config.prior_from)
    return [field_error("prior_from", problem)] if problem else []


def _recruitment_errors(config: StudyConfig, bad: set[str]) -> list[FieldError]:
    """The quotas of every condition must be able to reach the target size."""
    if bad & {"target_size", "quota", "conditions"} or not config.target_size:
        return []
    if not config.conditions:
        return []
    quotas = [c.get("quota", config.quota) if isinstance(c, dict) else 0 for c in config.conditions]
    if all(_is_int(q) and q > 0 for q in quotas) and sum(quotas) < config.target_size:
        problem = (
            f"the quotas of the conditions add up to {sum(quotas)}, below the "
            f"{label_of('target_size').lower()} of {config.target_size}: the target could "
            "never be reached"
        )
        return [field_error("quota", problem)]
    return []


CROSS_CHECKS = (
    _rating_modes_errors,
    _transition_prior_errors,
    _url_errors,
    _attention_errors,
    _conditions_errors,
    _prior_from_errors,
    _recruitment_errors,
    _selection_errors,
)


def config_errors(config: StudyConfig) -> list[FieldError]:
    """Every problem of ``config`` (not only the first), each naming its field and label."""
    errors = _declared_errors(config)
    for check in CROSS_CHECKS:
        errors += check(config, {e.field for e in errors})
    return errors


def check_config(config: StudyConfig) -> None:
    """Raise InvalidFieldsError listing every problem unless ``config`` is usable."""
    errors = config_errors(config)
    if errors:
        raise InvalidFieldsError(errors)


def doc_table() -> str:
    """The configuration table of docs/admin-api.md (checked against it by a test)."""
    lines = [
        "| key | kind | default | bounds | condition may override | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in SETTINGS.items():
        if not s.editable:
            continue
        shown = "null" if s.default is None else f"`{json.dumps(s.default, ensure_ascii=False)}`"
        if len(shown) > 40:
            shown = "a text (`StudyConfig`)"
        override = "yes" if s.override else ""
        lines.append(f"| `{name}` | {s.kind} | {shown} | {s.bounds()} | {override} | {s.help} |")
    return "\n".join(lines)


def config_of(study: Study) -> StudyConfig:
    """The typed configuration of ``study``."""
    return StudyConfig.from_json(study.config)


def participant_config(participant: Participant) -> StudyConfig:
    """The configuration a participant runs: the study's, with their condition's overrides."""
    return config_of(participant.study).for_condition(participant.condition)
