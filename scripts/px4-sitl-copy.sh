#!/usr/bin/env bash
# Make a runnable copy of the real PX4 SITL folder (../shared/autopilots/px4-1.14.0-sih).
#   scripts/px4-sitl-copy.sh SRC DST
# PX4's startup script runs its modules through bin/px4-<module> links to bin/px4. Where the
# folder was copied without links those arrive as small text files holding "px4", and the
# start fails ("px4-param: Permission denied"): this copies SRC to DST and makes them links
# again. Then: bash DST/start.sh WORKDIR [INSTANCE].
set -euo pipefail
src=${1:?usage: px4-sitl-copy.sh SRC DST}
dst=${2:?usage: px4-sitl-copy.sh SRC DST}
[ -x "$src/bin/px4" ] || { echo "no PX4 SITL at $src (bin/px4 missing)" >&2; exit 1; }
mkdir -p "$dst"
cp -a "$src/." "$dst/"
chmod -R u+w "$dst"
n=0
for f in "$dst"/bin/px4-*; do
  [ -L "$f" ] && continue
  case "$f" in *.sh) continue ;; esac
  if [ "$(stat -c %s "$f")" -lt 64 ] && [ "$(tr -d '[:space:]' < "$f")" = "px4" ]; then
    rm -f "$f"; ln -s px4 "$f"; n=$((n + 1))
  fi
done
echo "$dst: $n module links restored"
