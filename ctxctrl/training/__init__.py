"""Layer 4, above the controllers: a run's settings (config), what one iteration computes (rollout), the curriculum
trainer (train), its run folders (run_folder) and the dashboard's training jobs (jobs); the ``ctxctrl train``
command is :mod:`ctxctrl.apps.train_cli`.
"""
