#!/usr/bin/env bash
# A throw-away PostgreSQL server for the tests: scripts/pg_test_server.sh start|stop|url|restart
#
# start  initdb into a new temporary folder, serve on 127.0.0.1 only (a free port, trust auth,
#        unix socket inside that folder), create the database "rdyn"; prints the SQLAlchemy URL.
#        As root the server runs as an unprivileged user (RDYN_PG_USER, default nobody).
# stop   stop the server and delete its folder (fine to call when nothing runs).
# url    print the SQLAlchemy URL of the running server.
# restart [--immediate|--kill] [--down SECONDS]
#        crash the running server and start it again on the same folder and port (the URL stays
#        valid, the data are kept): --immediate (the default) is `pg_ctl stop -m immediate`,
#        --kill a SIGKILL of the postmaster (its backends exit on their own, then it starts
#        again: crash recovery from the WAL either way); --down: stay down that long first.
# stop-keep [--immediate|--kill]   the first half of restart: the server is down, kept
# start-again                      the second half: start it on its folder and port
#
# RDYN_PG_STATE (default /tmp/rdyn-pg-test.env) records where the running server lives, so
# start/stop/url of one shell session find each other.
set -euo pipefail

STATE=${RDYN_PG_STATE:-${TMPDIR:-/tmp}/rdyn-pg-test.env}
RUN_AS=${RDYN_PG_USER:-nobody}
DB_NAME=rdyn
SUPERUSER=rdyn

find_bin() {
  for dir in /usr/lib/postgresql/*/bin /usr/local/bin /usr/bin; do
    if [ -x "$dir/$1" ]; then echo "$dir/$1"; return 0; fi
  done
  echo "pg_test_server: $1 not found (install PostgreSQL's server package)" >&2
  return 1
}

as_server_user() {  # run a command as the unprivileged server user when we are root
  if [ "$(id -u)" = 0 ]; then
    runuser -u "$RUN_AS" -- "$@"
  else
    "$@"
  fi
}

free_port() {  # a port the kernel just handed out on loopback
  local py
  py=$(command -v python3 || command -v python3.11 || echo .venv/bin/python)
  "$py" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

url_of() { echo "postgresql+psycopg://${SUPERUSER}@127.0.0.1:$1/${DB_NAME}"; }

server_opts() {  # the postmaster's options for folder $1, port $2
  # Loopback only, socket in our folder, no fsync (test data), enough connections for the suite.
  # Without fsync a commit survives a crash of PostgreSQL (not of the machine): the WAL is in
  # the OS's cache. synchronous_commit stays on: off, a commit is acknowledged before its WAL
  # is written, and `restart` would lose acknowledged commits (scripts/chaos.py saw it).
  local opts="-c listen_addresses=127.0.0.1 -p $2 -k $1 -c fsync=off"
  opts+=" -c synchronous_commit=on -c full_page_writes=off -c max_connections=200"
  echo "$opts"
}

cmd_start() {
  if [ -f "$STATE" ]; then
    # shellcheck disable=SC1090
    . "$STATE"
    if as_server_user "$(find_bin pg_ctl)" -D "$PGDIR/data" status >/dev/null 2>&1; then
      url_of "$PGPORT"
      return 0
    fi
    rm -rf "$PGDIR" "$STATE"
  fi
  local initdb pg_ctl psql dir port
  initdb=$(find_bin initdb)
  pg_ctl=$(find_bin pg_ctl)
  psql=$(find_bin psql)
  dir=$(mktemp -d "${TMPDIR:-/tmp}/rdyn-pg.XXXXXX")
  if [ "$(id -u)" = 0 ]; then chown "$RUN_AS" "$dir"; fi
  as_server_user "$initdb" -D "$dir/data" -U "$SUPERUSER" -A trust -E UTF8 --no-locale \
    >"$dir/initdb.log" 2>&1 || { cat "$dir/initdb.log" >&2; rm -rf "$dir"; return 1; }
  port=$(free_port)
  if ! as_server_user "$pg_ctl" -D "$dir/data" -l "$dir/server.log" -o "$(server_opts "$dir" "$port")" \
    -w -t 60 start >/dev/null; then
    cat "$dir/server.log" >&2
    rm -rf "$dir"
    return 1
  fi
  printf 'PGDIR=%q\nPGPORT=%q\n' "$dir" "$port" >"$STATE"
  as_server_user "$psql" -h 127.0.0.1 -p "$port" -U "$SUPERUSER" -d postgres -qAt \
    -c "CREATE DATABASE ${DB_NAME}" >/dev/null
  url_of "$port"
}

cmd_stop() {
  [ -f "$STATE" ] || return 0
  # shellcheck disable=SC1090
  . "$STATE"
  if [ -d "$PGDIR/data" ]; then
    as_server_user "$(find_bin pg_ctl)" -D "$PGDIR/data" -m fast -w stop >/dev/null 2>&1 || true
  fi
  rm -rf "$PGDIR" "$STATE"
}

cmd_url() {
  [ -f "$STATE" ] || { echo "pg_test_server: not running (run: $0 start)" >&2; return 1; }
  # shellcheck disable=SC1090
  . "$STATE"
  url_of "$PGPORT"
}

stop_how() {  # usage check of [--immediate|--kill]: prints the mode
  case "${1:---immediate}" in
    --immediate | --kill) echo "${1:---immediate}" ;;
    *) echo "usage: $0 stop-keep|restart [--immediate|--kill] ..." >&2; return 2 ;;
  esac
}

cmd_stop_keep() {  # crash the server, keep its folder and state (start-again restarts it)
  local how
  how=$(stop_how "${1:-}") || return 2
  [ -f "$STATE" ] || { echo "pg_test_server: not running (run: $0 start)" >&2; return 1; }
  # shellcheck disable=SC1090
  . "$STATE"
  if [ "$how" = --immediate ]; then
    as_server_user "$(find_bin pg_ctl)" -D "$PGDIR/data" -m immediate -w stop >/dev/null
  else
    local postmaster
    postmaster=$(head -n 1 "$PGDIR/data/postmaster.pid")
    kill -KILL "$postmaster"
    while kill -0 "$postmaster" 2>/dev/null; do sleep 0.05; done
  fi
}

cmd_start_again() {  # start the stopped server on its folder and port again
  [ -f "$STATE" ] || { echo "pg_test_server: no server to start again" >&2; return 1; }
  # shellcheck disable=SC1090
  . "$STATE"
  local pg_ctl deadline=$((SECONDS + 60))
  pg_ctl=$(find_bin pg_ctl)
  # After a SIGKILL of the postmaster its backends notice and exit; until the last one has,
  # the shared memory is in use and a new postmaster refuses to start.
  until as_server_user "$pg_ctl" -D "$PGDIR/data" -l "$PGDIR/server.log" \
    -o "$(server_opts "$PGDIR" "$PGPORT")" -w -t 60 start >/dev/null 2>&1; do
    if [ "$SECONDS" -ge "$deadline" ]; then
      tail -n 20 "$PGDIR/server.log" >&2
      return 1
    fi
    sleep 0.2
  done
  url_of "$PGPORT"
}

cmd_restart() {
  local how=--immediate down=0
  while [ $# -gt 0 ]; do
    case "$1" in
      --immediate | --kill) how=$1 ;;
      --down)
        [ $# -ge 2 ] || { how=bad; break; }
        down=$2
        shift
        ;;
      *) how=bad ;;
    esac
    shift
  done
  if [ "$how" = bad ] || ! [[ "$down" =~ ^[0-9]+([.][0-9]+)?$ ]]; then
    echo "usage: $0 restart [--immediate|--kill] [--down SECONDS]" >&2
    return 2
  fi
  cmd_stop_keep "$how"
  sleep "$down"
  cmd_start_again
}

case "${1:-}" in
  start) cmd_start ;;
  stop) cmd_stop ;;
  url) cmd_url ;;
  restart) shift; cmd_restart "$@" ;;
  stop-keep) cmd_stop_keep "${2:-}" ;;
  start-again) cmd_start_again ;;
  *)
    echo "usage: $0 start|stop|url|stop-keep [--immediate|--kill]|start-again" \
      "|restart [--immediate|--kill] [--down SECONDS]" >&2
    exit 2
    ;;
esac
