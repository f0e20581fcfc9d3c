"""Entry point: ``python train.py experiment=<prepare_data|train_learned|...> [overrides]``."""
import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="configs", config_name="train")
def main(cfg: DictConfig):
    from mpf_train.run import run

    return run(cfg)


if __name__ == "__main__":
    main()
