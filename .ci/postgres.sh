#!/usr/bin/env bash
# Install (Debian's packages) and start a local PostgreSQL server for the many-worker tune
# test; print the URL the tests should use. Idempotent.
set -euo pipefail
if ! command -v pg_ctlcluster >/dev/null 2>&1; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null
fi
version=$(ls /usr/lib/postgresql | sort -n | tail -1)
if ! pg_lsclusters -h | grep -q "^$version main"; then
  pg_createcluster "$version" main >/dev/null
fi
pg_ctlcluster "$version" main start >/dev/null 2>&1 || true
for _ in $(seq 1 30); do
  su postgres -c "pg_isready -q" && break
  sleep 1
done
su postgres -c "psql -q -c \"ALTER USER postgres PASSWORD 'rlsweep'\"" >/dev/null
su postgres -c "psql -tAc \"SELECT 1 FROM pg_database WHERE datname='rlsweep_test'\"" | grep -q 1 \
  || su postgres -c "createdb rlsweep_test"
echo "postgresql://postgres:rlsweep@127.0.0.1:5432/rlsweep_test"
