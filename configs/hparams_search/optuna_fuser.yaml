# @package _global_
# Bayesian optimisation (Optuna's TPE, hydra-optuna-sweeper: `pip install -e '.[sweep]'`) of the
# fuser's eta, gamma, update form and the scale of Gamma, each trial an experiment=evaluate on the
# validation split, minimising MPF's MDB over the paper's three rows (optimized_metric: a dotted
# path into the run's results). The predictors run once (evaluation.prediction_cache: the first
# trial writes their samples, the others run only the fuser). Searching a predictor parameter
# reruns the predictors in every trial (each value has its own cache), e.g. the RH temperature:
#   'hydra.sweeper.params.model.rh.boltzmann.temperature=interval(0.1, 3.0)'  (around the fitted 0.326)
#   python train.py experiment=evaluate hparams_search=optuna_fuser ckpt_path=<last.ckpt>
# Add hydra/launcher=slurm to run the trials as cluster jobs (n_jobs at a time). The best
# trial is in <sweep dir>/optimization_results.yaml; `python -m mpf_train.sweep <sweep dir>`
# tabulates every trial. Choose here, then evaluate once on eval_split=test.
defaults:
  - override /hydra/sweeper: optuna

optimized_metric: results.mdb.paper.mpf
eval_split: val
evaluation:
  prediction_cache: ${paths.data_dir}/prediction_cache
  figures: false  # a job's figures cost more than its fuser; evaluate the chosen setting alone for them

hydra:
  mode: MULTIRUN
  sweeper:
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: ${seed}
      n_startup_trials: 8
    direction: minimize
    study_name: mpf_fuser
    storage: null
    n_trials: 32
    n_jobs: 1
    params:
      model.fuser.eta: interval(0.05, 1.0)
      model.fuser.gamma: interval(0.0, 0.2)
      model.fuser.update: choice(paper, likelihood)
      model.fuser.performance_metric.scale: interval(0.5, 8.0)
