# --help of each app: the app, the config groups and every option it reads, with its current value
# (this command line's overrides applied) and its description (flockrl/app/config/help.py renders
# ${flockrl.groups:} and ${flockrl.options:} from the dataclass schemas).
app_name: ${hydra.job.name}
header: ${hydra.help.app_name}
footer: |-
  key=value sets an option, group=option picks a group's option, -m key=a,b sweeps (a run per value).
  Hydra's own flags: --hydra-help.
  Tab completion: eval "$$(${hydra.help.app_name} -sc install=bash)"
template: |-
  ${hydra.help.header}

  == Config groups (group=option) ==
  ${flockrl.groups:}

  == Options (key=value), with the values this command line sets ==
  ${flockrl.options:}

  ${hydra.help.footer}
