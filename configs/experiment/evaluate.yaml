# @package _global_
# Evaluate MPF: roll it over every episode of eval_split (the belief carried from step to step,
# Algorithm 1) and evaluate the learned, RH and constant-velocity predictors, the static mixture
# (belief held at b0) and MPF on the same samples. Writes Table 1 (terminal, table1.md,
# table1.csv, results.json), the per-scene values (scenes.parquet), the figures and the runtime:
#   python train.py experiment=evaluate ckpt_path=logs/train_learned/runs/<run>/checkpoints/last.ckpt
# Without a learned predictor (no checkpoint): model.learned=null model.fused=[rh,cv].
# Choose fuser settings on eval_split=val; the test split is for the final table.
task: evaluate
eval_split: test
ckpt_path: null
