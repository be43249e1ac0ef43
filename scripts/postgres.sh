#!/usr/bin/env bash
# Makes sure a PostgreSQL server answers for the tests, and prints the URL to reach it.
#
# Order: a server already answering on 127.0.0.1:5432 (the development machines run one, trust
# auth, database `test`); else an installed cluster, started; else Debian's package,
# installed, started, with a password for `postgres` and a database `test`. Anything else
# fails loudly: the tests that need PostgreSQL must run, never be skipped, in CI.
set -euo pipefail

trust_url="postgres://postgres@127.0.0.1:5432/test"
password_url="postgres://postgres:kerb@127.0.0.1:5432/test"

answers() { pg_isready -q -h 127.0.0.1 -p 5432 2>/dev/null; }

start_installed() {
  local version
  version="$(ls /etc/postgresql 2>/dev/null | sort -V | tail -n 1)"
  [ -n "$version" ] || return 1
  pg_ctlcluster --skip-systemctl-redirect "$version" main start >&2 || true
  for _ in $(seq 1 30); do answers && return 0; sleep 1; done
  return 1
}

if answers || start_installed; then
  # A server we did not set up: use its trust auth if it has one, else our password.
  if psql "$trust_url" -Atqc 'SELECT 1' >/dev/null 2>&1; then echo "$trust_url"; exit 0; fi
  if psql "$password_url" -Atqc 'SELECT 1' >/dev/null 2>&1; then echo "$password_url"; exit 0; fi
  echo "FATAL: PostgreSQL answers on 127.0.0.1:5432 but neither $trust_url nor the" \
       "password URL connects (is there a database 'test'?)" >&2
  exit 1
fi

if command -v apt-get >/dev/null 2>&1; then
  echo "PostgreSQL is not installed: installing Debian's package" >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >&2
  start_installed || { echo "FATAL: the installed PostgreSQL did not start" >&2; exit 1; }
  su postgres -c "psql -q -c \"ALTER USER postgres PASSWORD 'kerb'\"" >&2
  su postgres -c "createdb test" >&2 || true
  echo "$password_url"
  exit 0
fi
echo "FATAL: no PostgreSQL on 127.0.0.1:5432 and no way to install one here" >&2
exit 1
