"""Scoring on datasets with ground truth: :mod:`.report` (what ``hsm_eval`` writes) and
:mod:`.robustness` (the paper's perturbation sweeps, ``hsm_eval --perturb``)."""
