#!/bin/sh
# Installs the pinned Python dependencies of the solver comparison (CasADi + IPOPT, opengen):
#   benches/python/install.sh            (uses python3 -m pip)
#   PYTHON=python3.11 benches/python/install.sh
# OpEn's generated solvers also need cargo and network access to crates.io (optimization_engine).
set -eu
here=$(cd "$(dirname "$0")" && pwd)
"${PYTHON:-python3}" -m pip install -r "$here/requirements.txt"
"${PYTHON:-python3}" -c "import casadi, opengen; print('casadi', casadi.__version__, '/ opengen installed')"
