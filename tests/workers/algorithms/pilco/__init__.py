"""Tests of workers.algorithms.pilco."""
