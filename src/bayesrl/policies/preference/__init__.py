"""Active policy learning from trajectory preference queries (thesis ch. 6, sec. 6.3–6.4).

The learner never sees a reward. It shows an expert pairs of K-step trajectories from a
common start state (TPQs), the expert says which one looks more like its target behaviour,
and the learner updates its posterior over the target policy θ* (sec. 6.2; the model is
:mod:`bayesrl.models.preference`, the sampler :mod:`bayesrl.inference.preference`).

- :mod:`~bayesrl.policies.preference.domains`: the chapter-6 benchmarks built from each
  domain's :attr:`~bayesrl.envs.core.BatchedCore.preference_task`, and their evaluation;
- :mod:`~bayesrl.policies.preference.expert`: the automated expert (sec. 6.4.1);
- :mod:`~bayesrl.policies.preference.human`: a person as the expert, answering in a Jupyter
  widget, with the answers saved to a session file that resumes;
- :mod:`~bayesrl.policies.preference.pictures`: a query's two trajectories drawn side by side;
- :mod:`~bayesrl.policies.preference.queries`: query selection, Random, QBD and EBC
  (sec. 6.3);
- :mod:`~bayesrl.policies.preference.learning`: the learner loops, ours (and the dialogue
  object both experts answer through) and BoTorch's ``PairwiseGP`` peer.
"""
