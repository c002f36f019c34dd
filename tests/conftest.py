"""Test-suite settings."""
import os

# Passive OpenMP waiting: busy-waiting threads slow torch down badly on a shared 2-core machine.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
