#!/usr/bin/env bash
# Make a runnable copy of the real PX4 SITL folder (../shared/autopilots/px4-1.14.0-sih).
#   scripts/px4-sitl-copy.sh SRC DST
# PX4's startup script runs its modules through bin/px4-<module> links to bin/px4. Where the
# folder was copied without links those arrive as small text files holding "px4", and the
# start fails ("px4-param: Permission denied"): this copies SRC to DST and makes them links
# again (aircap.sim_sitl.autopilots.runnable_px4_copy). Then: bash DST/start.sh WORKDIR.
set -euo pipefail
cd "$(dirname "$0")/.."
src=$(cd "${1:?usage: px4-sitl-copy.sh SRC DST}" && pwd)
mkdir -p "${2:?usage: px4-sitl-copy.sh SRC DST}"
dst=$(cd "$2" && pwd)
py=python3
[ -x .venv/bin/python ] && py=.venv/bin/python
exec "$py" -m aircap.sim_sitl.autopilots copy "$src" "$dst"
