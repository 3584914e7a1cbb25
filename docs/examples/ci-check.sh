#!/usr/bin/env bash
# Certify a controller in CI and re-check the certificate from its files (docs/ci.md).
#   docs/examples/ci-check.sh MODEL SPEC [OUT]
# Exit status: 0 certified and verified, 1 not certified (or a check failed), 2 bad input, 3 internal error.
set -euo pipefail
model=${1:?usage: ci-check.sh MODEL SPEC [OUT]}
spec=${2:?usage: ci-check.sh MODEL SPEC [OUT]}
out=${3:-nnsynth-out/ci}

# 1. synthesize and certify; JUnit for the CI's test view, JSON for scripts
mkdir -p "$out"
status=0
nnsynth-check "$model" "$spec" --out "$out" --junit "$out/junit.xml" --json > "$out/summary.json" || status=$?
if [ "$status" -ge 2 ]; then
    exit "$status"  # bad input or an internal error: there is no certificate to check
fi
python3 -c 'import json, sys; s = json.load(open(sys.argv[1])); print(s["verdict"] + ":", s["reason"])' "$out/summary.json"

# 2. re-derive every verdict from the written files, without the synthesis
nnsynth-check verify "$out/certificate.json" > "$out/verify.txt" || status=$?

# 3. a Markdown summary for the job log
nnsynth-check report "$out/certificate.json" --markdown
exit "$status"
