#!/bin/bash
# Copy the extracted robot models a GPU machine needs (URDFs, markers and the processed mesh
# cache, no raw meshes) into .carry/assets (git-ignored), small enough to carry there.
set -euo pipefail
src=${FACTORY_ASSET_CACHE:-$HOME/.cache/swept-factory/assets}
dst=.carry/assets
rm -rf "$dst" && mkdir -p "$dst"
(cd "$src" && find . \( -name '*.urdf' -o -name '*.xacro' -o -name '.complete.json' -o -path './meshes/*' -o -path './generated/*' \) -print0 \
  | tar --null -cf - -T -) | (cd "$dst" && tar -xf -)
du -sh "$dst"
