#!/bin/bash
# Stands in for "$PY" in experiments/gpu_pieces.sh (PY=$PWD/bench/python_serial_compiles.sh):
# runs "python3 -m experiments ARGS" with dexjax.train.loop.PRECOMPILE off, i.e. the cold start's
# programs compiled one after another at first call, as before session 48: the serial peer of
# the overlapped compiles' GPU A/B (bench/README.md, "Session 48").
[ "$1" = "-m" ] && [ "$2" = "experiments" ] || { echo "usage: $0 -m experiments ARGS" >&2; exit 2; }
shift 2
exec "${PYTHON:-python3}" -c "import runpy, sys; import dexjax.train.loop as l; l.PRECOMPILE = False; sys.argv = ['experiments'] + sys.argv[1:]; runpy.run_module('experiments', run_name='__main__', alter_sys=True)" "$@"
