#!/usr/bin/env bash
# Fetch the pinned three.js for the report's offline 3D viewer (idempotent; never fatal).
#
#   scripts/fetch-three.sh [DEST]    # default: $SURFACESPLAT_THREE_DIR, else ${VENV:-.venv}/share/surfacesplat/three
#
# Takes the npm tarball of three@VERSION with `npm pack`, checks it against the registry's pinned sha512 `integrity`,
# and keeps only what the report copies: build/three.min.js and examples/js/controls/OrbitControls.js (both classic
# scripts, which load from file:// pages where ES modules are blocked), the LICENSE and a VERSION file.
# Without npm, or when the download or the check fails, it warns and exits 0: the report then says the viewer is
# unavailable.
set -uo pipefail
cd "$(dirname "$0")/.."

VERSION=0.147.0  # the last three.js with the classic (non-module) builds of both files
INTEGRITY=sha512-LPTOslYQXFkmvceQjFTNnVVli2LaVF6C99Pv34fJypp8NbQLbTlu3KinZ0zURghS5zEehK+VQyvWuPZ/Sm8fzw==
DEST=${1:-${SURFACESPLAT_THREE_DIR:-${VENV:-.venv}/share/surfacesplat/three}}
FILES=(build/three.min.js examples/js/controls/OrbitControls.js LICENSE)

warn() { echo "[fetch-three] WARNING: $*; the report's 3D viewer will be unavailable" >&2; exit 0; }

if [[ $(cat "$DEST/VERSION" 2>/dev/null) == "$VERSION" ]]; then
    exit 0
fi
command -v npm >/dev/null && command -v node >/dev/null || warn "npm/node not found"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
echo "[fetch-three] fetching three@$VERSION (npm pack)"
tarball=$(cd "$tmp" && npm pack --silent "three@$VERSION" 2>/dev/null | tail -n 1) || warn "npm pack three@$VERSION failed"
[[ -s $tmp/$tarball ]] || warn "npm pack three@$VERSION gave no tarball"
got=$(node -e 'const c = require("crypto"), fs = require("fs");
process.stdout.write("sha512-" + c.createHash("sha512").update(fs.readFileSync(process.argv[1])).digest("base64"));' \
    "$tmp/$tarball") || warn "cannot hash $tarball"
[[ $got == "$INTEGRITY" ]] || warn "three@$VERSION tarball integrity $got differs from the pinned $INTEGRITY"
tar -xzf "$tmp/$tarball" -C "$tmp" "${FILES[@]/#/package/}" || warn "three@$VERSION tarball lacks ${FILES[*]}"
mkdir -p "$DEST" || warn "cannot create $DEST"
for f in "${FILES[@]}"; do
    cp "$tmp/package/$f" "$DEST/$(basename "$f")" || warn "cannot write $DEST"
done
echo "$VERSION" >"$DEST/VERSION"
echo "[fetch-three] three@$VERSION in $DEST"
