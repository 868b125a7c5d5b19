#!/usr/bin/env bash
# The import-layer contract (pyproject.toml [tool.importlinter]) on a staged copy of the package tree.
# planners/ and models/ install as vertiplan.planners / vertiplan.models through setuptools'
# package-dir mapping; import-linter (grimp) walks the vertiplan/ folder only, so it would not see
# them. The stage is vertiplan/ with planners/ and models/ inside it, as symlinks to the files.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bin="$(cd "${1:-$root/.venv/bin}" && pwd)"  # absolute: the contract runs from the stage
stage="$root/build/importlinter"
rm -rf "$stage"
mkdir -p "$stage"
cp -rs "$root/vertiplan" "$stage/vertiplan"
cp -rs "$root/planners" "$stage/vertiplan/planners"
cp -rs "$root/models" "$stage/vertiplan/models"
find "$stage" -name __pycache__ -prune -exec rm -rf {} +
# run from the stage (not the repo root, whose vertiplan/ would shadow it) with caching off
cd "$stage"
PYTHONPATH="$stage" "$bin/lint-imports" --config "$root/pyproject.toml" --no-cache
