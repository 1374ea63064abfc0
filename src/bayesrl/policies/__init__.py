"""The agents and loops that wire posteriors into action selection, the baselines, and the
learner contract (:mod:`bayesrl.policies.learners`)."""
