#!/bin/bash
# Stands in for "$PY" in experiments/gpu_pieces.sh (PY=$PWD/bench/python_compile_events.sh):
# runs "python3 -m experiments ARGS" with jax's compile events appended as JSON lines to
# $COMPILE_EVENTS (bench/compile_events.py); SERIAL=1 also sets dexjax.train.loop.PRECOMPILE
# off (the cold start's programs compiled one after another), PRECOMPILE=auto|all|chunk|lowered|off picks
# that schedule.
[ "$1" = "-m" ] && [ "$2" = "experiments" ] || { echo "usage: $0 -m experiments ARGS" >&2; exit 2; }
exec "${PYTHON:-python3}" -m bench.compile_events ${SERIAL:+--serial} \
  ${PRECOMPILE:+--precompile "$PRECOMPILE"} "$@"
