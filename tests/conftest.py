import os
import sys

# Tests import the counter env as a plain module; keep one thread per worker on a 2-core machine.
sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("OMP_NUM_THREADS", "1")
