"""
ROS 2 nodes: thin adapters between the core library, CAN and the ROS graph.

A node's numerics run in its own threads only: unless the environment says otherwise, the
BLAS behind numpy gets one thread, set here, before any node module imports numpy. Its
default thread pool spins while it waits for work and competes with the executor and the
bus reader on a loaded machine: with four busy processes beside it, one weight fit of the
generalising feedforward (then a 3,200 x 24 least-squares problem, the ilc node's trial
callback) took 168 ms instead of 14 ms, and a valve_host beside three emulators once
stopped answering services for over 20 s.
"""

import os

for _name in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_name, '1')
