#!/bin/bash
# Stands in for "$PY" in experiments/gpu_pieces.sh (PY=$PWD/bench/python_serial_compiles.sh):
# runs "python3 -m experiments ARGS" with dexjax.train.loop.PRECOMPILE off, i.e. the cold start's
# programs compiled one after another at first call, as before session 48: the serial peer of
# the overlapped compiles' GPU A/B (bench/README.md, "Session 48"). Compile events as in
# bench/python_compile_events.sh when $COMPILE_EVENTS is set.
[ "$1" = "-m" ] && [ "$2" = "experiments" ] || { echo "usage: $0 -m experiments ARGS" >&2; exit 2; }
SERIAL=1 exec "$(dirname "$0")/python_compile_events.sh" "$@"
