#!/usr/bin/env bash
# Start a throwaway PostgreSQL on 127.0.0.1 for the storage tests and print its URL.
# Needs Debian's postgresql package (installed by .ci/run). Data lives under $PGROOT.
set -euo pipefail
PGROOT=${PGROOT:-/tmp/hilobc-pg}
PORT=${PGPORT:-55432}
BIN=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n1)
if ! su postgres -c "$BIN/pg_ctl -D $PGROOT/data status" >/dev/null 2>&1; then
  rm -rf "$PGROOT"
  mkdir -p "$PGROOT"
  chown postgres "$PGROOT"
  su postgres -c "$BIN/initdb -D $PGROOT/data -A trust -U postgres" >/dev/null
  su postgres -c "$BIN/pg_ctl -D $PGROOT/data -o '-c listen_addresses=127.0.0.1 -p $PORT -k $PGROOT' -l $PGROOT/log -w start" >/dev/null
  su postgres -c "psql -h 127.0.0.1 -p $PORT -U postgres -c 'CREATE DATABASE hilobc_test'" >/dev/null
fi
echo "postgresql+psycopg2://postgres@127.0.0.1:$PORT/hilobc_test"
