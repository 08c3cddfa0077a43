#!/bin/sh
# The GPU check (run.py --help says what it does). PYTHON picks the interpreter whose NVIDIA
# wheels, torch and transformers are used; default python3.
exec "${PYTHON:-python3}" "$(dirname "$0")/run.py" "$@"
