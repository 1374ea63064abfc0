"""Model declarations: what is believed, not how it is fitted (see bayesrl.inference)."""
