"""A tiny, randomly initialised Qwen2.5-VL or Qwen3-VL with its processor, built offline.

For tests and benchmarks only: the weights are random, so its answers are noise, but the
architecture, the processor, the chat template and the files on disk are the real ones,
so the local backend and real inference servers (benchmarks/bench_real_server.py) run on
it exactly as on a downloaded checkpoint. The byte-level BPE tokenizer is trained here
on a few answer strings; nothing is fetched.
"""
from __future__ import annotations

import json
from pathlib import Path

VOCAB = ["wood", "steel", "aluminum", "plastic", "rubber", "foam", "fabric", "leather", "glass", "ceramic",
         "stone", "paper"]
SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>",
           "<|video_pad|>"]
CHAT = ("{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
        "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
        "{% for c in message['content'] %}{% if c['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
        "{% elif c['type'] == 'text' %}{{ c['text'] }}{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
        "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}")


def build_tiny_qwen(out_dir: str | Path, arch: str = "qwen2_5_vl", head_dim: int = 16, max_positions: int = 2048) -> None:
    """A randomly initialised Qwen2.5-VL or Qwen3-VL (< 1 MB at head_dim 16) with a byte-level BPE
    trained here. `head_dim` 64 suits servers whose CPU attention needs it (vLLM rejects 16)."""
    import torch
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, Qwen2VLImageProcessor

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=SPECIAL,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    corpus = [json.dumps({"material": v, "shore_scale": s, "shore_min": 20, "shore_max": 40, "confidence": 0.5})
              for v in VOCAB for s in "AD"]
    corpus.append("user assistant You are labelling the physical material of one part. Answer with JSON only.")
    tok.train_from_iterator(corpus, trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    fast.chat_template = CHAT
    ids = {s: fast.convert_tokens_to_ids(s) for s in SPECIAL}
    specials = dict(image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
                    vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"])
    heads = 4 if head_dim == 16 else 2
    hidden = heads * head_dim
    text = dict(vocab_size=len(fast), hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=2,
                num_attention_heads=heads, num_key_value_heads=2 if heads == 4 else 1, max_position_embeddings=max_positions,
                pad_token_id=ids["<|endoftext|>"])
    half = head_dim // 2  # mrope sections (t, h, w) sum to head_dim / 2, in Qwen's 1 : 1.5 : 1.5
    t = half // 4
    rope = {"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [t, (half - t) // 2, (half - t) // 2]}
    vision_hidden = 32 if head_dim == 16 else 2 * head_dim
    vision = dict(depth=2, hidden_size=vision_hidden, intermediate_size=2 * vision_hidden, num_heads=2,
                  out_hidden_size=hidden, spatial_merge_size=2, temporal_patch_size=2)
    if arch == "qwen2_5_vl":
        from transformers import (Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor,
                                  Qwen2VLVideoProcessor)
        pixels = dict(min_pixels=28 * 28 * 4, max_pixels=28 * 28 * 16)
        proc = Qwen2_5_VLProcessor(image_processor=Qwen2VLImageProcessor(**pixels), tokenizer=fast,
                                   video_processor=Qwen2VLVideoProcessor(**pixels), chat_template=CHAT)
        cfg = Qwen2_5_VLConfig(
            text_config=dict(text, rope_parameters=rope, bos_token_id=ids["<|endoftext|>"],
                             eos_token_id=ids["<|im_end|>"]),
            vision_config=dict(vision, patch_size=14, window_size=56, fullatt_block_indexes=[1]), **specials)
        model_cls = Qwen2_5_VLForConditionalGeneration
    else:
        from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration, Qwen3VLProcessor, Qwen3VLVideoProcessor
        pixels = dict(min_pixels=32 * 32 * 4, max_pixels=32 * 32 * 16, patch_size=16, merge_size=2)
        proc = Qwen3VLProcessor(image_processor=Qwen2VLImageProcessor(**pixels), tokenizer=fast,
                                video_processor=Qwen3VLVideoProcessor(patch_size=16, merge_size=2), chat_template=CHAT)
        cfg = Qwen3VLConfig(
            text_config=dict(text, head_dim=head_dim, rope_parameters=dict(rope, mrope_interleaved=True)),
            vision_config=dict(vision, patch_size=16, num_position_embeddings=64, deepstack_visual_indexes=[1]),
            **specials)
        model_cls = Qwen3VLForConditionalGeneration
    torch.manual_seed(0)
    model = model_cls(cfg)
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.save_pretrained(out_dir)
    proc.save_pretrained(out_dir)
