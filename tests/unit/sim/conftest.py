import os

# MuJoCo is single-threaded; keep BLAS/OpenMP from oversubscribing the 2 CI cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")
