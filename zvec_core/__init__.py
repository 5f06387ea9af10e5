"""ZVeC: zero-shot vehicle completion for LiDAR scans of parking garages."""

import os

# Parallelism is per vehicle (the scan flow's task threads), and the numeric work is many
# small arrays and matrices. OpenBLAS's own threads, started with the library, contend
# with a second task thread for the cores: here (2 cores, 65 k-point vehicles) two
# prior completions in threads ran 1.07× as fast as one after the other with OpenBLAS's
# default thread count and 1.88× with one thread. The count is read when the library
# loads (scipy's copy, which the body fit's solver uses, loads with zvec_core's modules);
# a value the user set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
