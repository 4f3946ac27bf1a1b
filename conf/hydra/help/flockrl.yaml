# --help of flockrl-train and flockrl-eval: the app, its config groups, and every option with its
# current value (this command line's overrides applied) and its description (flockrl/app/help.py
# renders ${flockrl.options:} from the dataclass schemas).
app_name: ${hydra.job.name}
header: ${hydra.help.app_name}
footer: |-
  key=value sets an option, group=option picks a group's option, -m key=a,b sweeps (a run per value).
  Hydra's own flags: --hydra-help.
  Tab completion: eval "$$(${hydra.help.app_name} -sc install=bash)"
template: |-
  ${hydra.help.header}

  == Config groups (group=option) ==
  $APP_CONFIG_GROUPS

  == Options (key=value), with the values this command line sets ==
  ${flockrl.options:}

  ${hydra.help.footer}
