# Main config. Pick a mode with `experiment=...` (prepare_data, train_learned, evaluate, pipeline).
# Every key here, in an experiment, hparams_search or debug file is checked against the schema
# (mpf_train/config_schema.py): train_schema for these top-level keys, the _target_'s signature
# for the instantiated groups (data, model, trainer, callbacks, logger); unknown keys are errors.
defaults:
  - train_schema
  - _self_
  - data: sumo_cologne8
  - model: mpf
  - trainer: default
  - callbacks: default
  - logger: tensorboard
  - paths: default
  - hydra: default
  - experiment: null
  - hparams_search: null
  - debug: null

# what run() does: prepare_data | train_learned | finetune_fuser | evaluate | pipeline
task: train_learned
task_name: ${task}
seed: 42
train: true
test: false
# resume a run (full trainer state) from this checkpoint
ckpt_path: null
# number of scene plots written by prepare_data
num_scene_plots: 2
# evaluate / pipeline: the split evaluated, and the statistics of Table 1
eval_split: test
# evaluate: which weights ckpt_path initialises: auto (a fine-tuned checkpoint: every predictor and
# the fuser; a train_learned one: the learned predictor) | learned | all. With all, a setting given on the
# command line (model.fuser.eta=..., a sweep's values) keeps its value; the others take the checkpoint's
load_scope: auto
# a hyper-parameter sweeper's objective (hparams_search=optuna_fuser): a dotted path into what the
# task returns, e.g. results.mdb.paper.mpf or metrics.val/minADE; null: the task returns its dict
optimized_metric: null
tune_malloc: true       # glibc keeps freed blocks up to 256 MiB for reuse (fewer page faults; the same values): mpf_train/allocator.py, docs/benchmarks.md
evaluation:
  cvar_alpha: 0.1       # CVaR of the worst 10 % of scenes
  num_bootstrap: 1000   # resamples of the agent tracks for the CVaR and paired intervals
  prediction_cache: null  # a folder: evaluate reads the predictors' samples from there (one pass makes them; mpf_train/prediction_cache.py)
  figures: true         # evaluate: write the figures (violins, learned-vs-RH scatter, beliefs, scene plots); sweeps turn them off
