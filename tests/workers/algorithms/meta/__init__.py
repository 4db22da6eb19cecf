"""Tests of workers.algorithms.meta."""
