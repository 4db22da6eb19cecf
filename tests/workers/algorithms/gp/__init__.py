"""Tests of workers.algorithms.gp."""
