# @package _global_
# The paper's learning-rate study (Table 3) and beyond: a hydra multirun of experiment=evaluate
# over the fuser's eta, its update form and the scale of Gamma, on the validation split
# (choose there; the test split is for the final table):
#   python train.py experiment=evaluate hparams_search=eta_sweep ckpt_path=<last.ckpt>
#   python -m mpf_train.sweep logs/evaluate/multiruns/<time>        # the MDB table
# Narrow it on the command line (a swept key given there replaces the one here), e.g.
# model.fuser.update=paper model.fuser.performance_metric.scale=1.0 (the paper's 4 runs).
# The predictors run once: the first job writes their samples to evaluation.prediction_cache and
# every other job only runs the fuser on them (seconds). One process per job: no trainer=ddp.
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model.fuser.eta: 0.1,0.4,0.7,1.0
      model.fuser.update: paper,likelihood
      model.fuser.performance_metric.scale: 1.0,4.0

eval_split: val
evaluation:
  prediction_cache: ${paths.data_dir}/prediction_cache
  figures: false  # a job's figures cost more than its fuser; evaluate the chosen setting alone for them
