#!/usr/bin/env bash
# Start a throwaway PostgreSQL on 127.0.0.1 for the storage tests and print its URL.
# Needs Debian's postgresql package (installed by .ci/run). Data lives under $PGROOT.
# Idempotent: a server already running from $PGROOT is reused; a busy port moves to the next.
set -euo pipefail
PGROOT=${PGROOT:-/tmp/hilobc-pg}
BIN=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n1)
if su postgres -c "$BIN/pg_ctl -D $PGROOT/data status" >/dev/null 2>&1; then
  cat "$PGROOT/url"
  exit 0
fi
rm -rf "$PGROOT"
mkdir -p "$PGROOT"
chown postgres "$PGROOT"
su postgres -c "$BIN/initdb -D $PGROOT/data -A trust -U postgres" >/dev/null
for PORT in $(seq "${PGPORT:-55432}" $(( ${PGPORT:-55432} + 8 ))); do
  if su postgres -c "$BIN/pg_ctl -D $PGROOT/data -o '-c listen_addresses=127.0.0.1 -p $PORT -k $PGROOT' -l $PGROOT/log -w start" >/dev/null 2>&1; then
    su postgres -c "psql -h 127.0.0.1 -p $PORT -U postgres -c 'CREATE DATABASE hilobc_test'" >/dev/null
    echo "postgresql://postgres@127.0.0.1:$PORT/hilobc_test" | tee "$PGROOT/url"
    exit 0
  fi
done
echo "could not start PostgreSQL (see $PGROOT/log)" >&2
exit 1
