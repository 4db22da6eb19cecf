"""Tests of workers.algorithms.bo."""
