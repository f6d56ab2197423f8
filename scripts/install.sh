#!/usr/bin/env bash
# Creates ./.venv with ppl_rl and its pinned dependencies.
# Usage: bash scripts/install.sh [extra]   (extra: test, dev, ...; default: none)
set -euo pipefail
cd "$(dirname "$0")/.."
extra="${1:-}"
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# torch first and exactly: an open range would resolve to a multi-GB CUDA build.
.venv/bin/python -m pip install -q "torch==2.13.0"
spec="."
[ -n "$extra" ] && spec=".[${extra}]"
.venv/bin/python -m pip install -q -c constraints.txt -e "$spec"
echo "installed ppl_rl into $(pwd)/.venv"
