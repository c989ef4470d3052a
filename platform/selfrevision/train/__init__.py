"""Supervised fine-tuning on distilled plans: examples and collation, the Ray Train worker, checkpoints.

- ``config``      the train job's schema (``conf/train.yaml``).
- ``data``        distill rows -> prompt/completion examples, the dev split, the loss-masking collator.
- ``trainer``     the function each Ray Train worker runs (TRL ``SFTTrainer`` with DeepSpeed).
- ``records``     what a run writes besides weights: ``selfrevision.json`` (how to prompt a checkpoint).
- ``checkpoint``  that metadata in every checkpoint and the export of the best one.

The Ray Train builder is :mod:`pipelines.train`, the driver :mod:`pipelines.train_job`.
"""
