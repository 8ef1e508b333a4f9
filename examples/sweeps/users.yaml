# rdyn sweep examples/sweeps/users.yaml: oracle and noisy users, with and without
# "about the same" answers, k = 2: 4 cells of 10 truths × 30 queries (YAML; TOML works the same).
out: ../../results/sweep-users
base:
  world: random
  truths: 10
  queries: 30
  screen: "128:256"
  threads: 1
  evidence: false
grid:
  user: [oracle, noisy]
  weak-answers: [false, true]
