"""Baseline learners of the thesis's chapter-5 comparisons (see bayesrl.policies.learners)."""
