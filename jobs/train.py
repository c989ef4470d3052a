"""Self-distilled SFT: ``python jobs/train.py [config=FILE] [key=value ...]`` (or via ``ray job submit``).

Fine-tunes the model on its own distilled plans with Ray Train (TRL's SFTTrainer under DeepSpeed
in every worker), sweeping the learning rates and exporting the best checkpoint by dev loss as a
Hugging Face folder the engines load. ``input=`` is a distill run folder. Re-running with the
same ``run_name`` resumes from the latest checkpoints. Defaults: ``conf/train.yaml``.
"""

import sys

from pipelines.train_job import run_train
from selfrevision.runtime import run_job
from selfrevision.train.config import TrainConfig

if __name__ == "__main__":
    sys.exit(run_job("train", TrainConfig, run_train))
