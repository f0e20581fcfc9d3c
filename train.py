"""Entry point: ``python train.py experiment=<prepare_data|train_learned|...> [overrides]``."""
import hydra
from omegaconf import DictConfig

import mpf_train  # noqa: F401  (registers the ${mpf_cwd:} resolver the paths config uses)


@hydra.main(version_base="1.3", config_path="configs", config_name="train")
def main(cfg: DictConfig):
    from mpf_train.entry import optimized_value, run

    # a sweeper (hparams_search=optuna_fuser) minimises the number at cfg.optimized_metric
    return optimized_value(run(cfg), cfg.get("optimized_metric"))


if __name__ == "__main__":
    main()
