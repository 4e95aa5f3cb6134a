#!/usr/bin/env bash
# Start / stop a throw-away PostgreSQL server on 127.0.0.1 for the sweep tests.
#   source .ci/postgres.sh; pg_start && export COMTRAQ_TEST_POSTGRES_URL; ...; pg_stop
# PostgreSQL refuses to run as root: as root the server runs as the `postgres` user.
# Installs PostgreSQL with apt only if no server binaries are found.

pg_bindir() {
  ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1
}

pg_as() {  # run a command as the server's user
  if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}

pg_start() {
  PG_BIN=$(pg_bindir)
  if [ -z "$PG_BIN" ]; then
    echo "PostgreSQL not found: installing it with apt"
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null; } || return 1
    PG_BIN=$(pg_bindir)
    [ -n "$PG_BIN" ] || return 1
  fi
  if [ "$(id -u)" = 0 ] && ! id postgres >/dev/null 2>&1; then
    useradd --system --no-create-home postgres || return 1
  fi
  PG_DIR=$(mktemp -d /tmp/comtraq-pg.XXXXXX) || return 1
  [ "$(id -u)" = 0 ] && { chown postgres "$PG_DIR" || return 1; }
  PG_PORT=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])') || return 1
  pg_as "$PG_BIN/initdb" -D "$PG_DIR/data" -A trust -U postgres >"$PG_DIR/initdb.log" 2>&1 || { cat "$PG_DIR/initdb.log"; return 1; }
  pg_as "$PG_BIN/pg_ctl" -D "$PG_DIR/data" -l "$PG_DIR/server.log" -w -t 60 \
    -o "-p $PG_PORT -k $PG_DIR -c listen_addresses=127.0.0.1" start >/dev/null || { cat "$PG_DIR/server.log"; return 1; }
  pg_as "$PG_BIN/createdb" -h 127.0.0.1 -p "$PG_PORT" -U postgres comtraq_ci || return 1
  COMTRAQ_TEST_POSTGRES_URL="postgresql://postgres@127.0.0.1:$PG_PORT/comtraq_ci"
  echo "PostgreSQL $("$PG_BIN/postgres" --version | awk '{print $3}') running at $COMTRAQ_TEST_POSTGRES_URL"
}

pg_stop() {
  if [ -n "${PG_DIR:-}" ] && [ -d "$PG_DIR/data" ]; then
    pg_as "$PG_BIN/pg_ctl" -D "$PG_DIR/data" -m fast -w stop >/dev/null 2>&1 || true
  fi
  [ -n "${PG_DIR:-}" ] && rm -rf "$PG_DIR"
  PG_DIR=""
}
