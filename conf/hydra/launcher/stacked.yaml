# Sweep jobs that differ only in `stack`'s keys train as one job, side by side in one process
# (flockrl's own launcher): one batch of flocks and one update call for all of them, each job in
# its own directory with its own files.   flockrl-train -m seed=0,1,2 hydra/launcher=stacked ...
_target_: hydra_plugins.flockrl_stacked_launcher.stacked_launcher.StackedLauncher
stack: [seed]
group_size: null
