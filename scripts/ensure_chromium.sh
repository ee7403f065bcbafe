#!/usr/bin/env bash
# Make sure Debian's chromium is installed (the viewer tests drive it with Playwright; Playwright's own browser
# download is not used). Installs it with apt-get when missing and running as root. With CI=true a failure to
# install is an error (the tests must not be skipped there); elsewhere it is a warning and the viewer tests skip.
set -uo pipefail
if command -v chromium >/dev/null 2>&1 || [ -x /usr/bin/chromium ]; then
  exit 0
fi
fail() {
  if [ "${CI:-}" = "true" ]; then
    echo "ensure_chromium: $1 (CI=true: the viewer tests need it)" >&2
    exit 1
  fi
  echo "ensure_chromium: $1; the viewer tests will be skipped" >&2
  exit 0
}
command -v apt-get >/dev/null 2>&1 || fail "chromium is missing and apt-get is not available"
[ "$(id -u)" -eq 0 ] || fail "chromium is missing and installing it needs root (apt-get install chromium)"
echo "ensure_chromium: installing Debian's chromium with apt-get" >&2
export DEBIAN_FRONTEND=noninteractive
if ! { apt-get update -q && apt-get install -y -q chromium; } >/tmp/ensure_chromium.log 2>&1; then
  tail -20 /tmp/ensure_chromium.log >&2
  fail "apt-get install chromium failed"
fi
[ -x /usr/bin/chromium ] || fail "chromium installed but /usr/bin/chromium is missing"
