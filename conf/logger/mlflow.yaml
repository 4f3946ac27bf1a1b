# MLflow (pip install 'flockrl[mlflow]'):  flockrl-train logger=mlflow logger.tracking_uri=http://host:5000
defaults:
  - /MLflowConfig@_here_
  - _self_
experiment: null
project: flockrl
tracking_uri: null
