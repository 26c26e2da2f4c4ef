"""The seed study, as a package of its own.

The seed study trains Dueling DQN (mean and max advantage aggregation) and Monte-Carlo
REINFORCE (with and without a TD(0)-trained value baseline) on CartPole-v1 and
Acrobot-v1, 5 seeds, 500 episodes, tuned by minimising regret (docs/seed-report.md).
This package reruns it on the general tool: ``report`` trains its grid of eight presets
(``rlsweep.presets``) and writes one page (``page``), ``claims`` holds its conclusions
as data and tests them as one family, and ``study`` runs its whole procedure (a sweep
per experiment, then the presets and the picks). Nothing outside this package and the
command line imports it.
"""
