"""A LoRA-merged checkpoint of a base model, made as the train job's export makes one.

``python tests/support/merged_lora.py BASE OUT``, run by the main environment's interpreter (it has
PEFT; the vLLM environment does not): LoRA adapters on the language model's attention projections
with non-zero weights (so the merged model generates differently from its base), saved as an adapter
folder beside the base model's processor files, then :func:`selfrevision.train.lora.merge_adapter`,
the train job's own merge, into ``OUT``.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path


def main(base: str, out: str) -> None:
    import torch
    from peft import LoraConfig, get_peft_model
    from transformers import AutoModelForImageTextToText

    from selfrevision.train.lora import merge_adapter

    torch.manual_seed(0)
    model = AutoModelForImageTextToText.from_pretrained(base, dtype="auto")
    config = LoraConfig(r=4, lora_alpha=32, target_modules=["q_proj", "v_proj"], init_lora_weights=False,
                        exclude_modules=r"(.*\.)?visual(\..*)?")
    adapted = get_peft_model(model, config)
    with tempfile.TemporaryDirectory(prefix="lora-adapter-") as adapter:
        adapted.save_pretrained(adapter)
        for path in Path(base).iterdir():  # the processor and tokenizer files, as a checkpoint holds them
            if path.is_file() and not path.name.endswith((".safetensors", ".bin")) and path.name != "config.json":
                shutil.copy2(path, Path(adapter) / path.name)
        merge_adapter(adapter, base, out)


if __name__ == "__main__":
    main(*sys.argv[1:3])
