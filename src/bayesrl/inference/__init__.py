"""Inference behind the library's Bayesian models: estimators, surrogates and acquisition."""
