"""Tests of workers.algorithms.mpc."""
