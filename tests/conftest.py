"""Test-suite settings."""
import stages  # noqa: F401  (first: it sets OMP_WAIT_POLICY=PASSIVE before any test module loads torch)
