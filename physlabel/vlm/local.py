"""A vision-language model run in-process through Hugging Face transformers (weights stay local).

The model is a local folder (`save_pretrained` layout) or a hub id already in the local
Hugging Face cache; nothing is ever downloaded (local_files_only). Qwen2.5-VL and Qwen3-VL
class models load through AutoProcessor + AutoModelForImageTextToText.

Query task: no free generation. The answer JSON is built field by field by ranking closed
sets with the model's log-likelihoods, so it is always schema-valid:
  1. material: every vocabulary word is appended after the assistant prefix
     `{"material": "` (tokenised in context, closing quote included) and scored in one
     batched forward pass; the score is the sum of the candidate tokens' log-probs;
  2. shore scale: "A" / "D" scored the same way after the chosen material;
  3. hardness: each bin `lo, "shore_max": hi` scored after `"shore_min": `.
Confidence is the winner's softmax-normalised probability over the vocabulary.
Refine, ask and describe: greedy generation (do_sample=False) of the conversation + images
(the stage validates or grounds the text).
Details: docs/vlm_local.md.
"""
from __future__ import annotations

import io
import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Any, Sequence

from physlabel.errors import UserError
from physlabel.fsutil import model_folder_kind
from physlabel.vlm.base import Completion, VLMError, VLMRequest, turns

HINT = ("pass --model with a local folder of a Qwen2.5-VL / Qwen3-VL model (transformers save_pretrained "
        "layout) or a hub id already in the local Hugging Face cache, e.g. download "
        "Qwen/Qwen2.5-VL-3B-Instruct with `huggingface-cli download Qwen/Qwen2.5-VL-3B-Instruct "
        "--local-dir DIR` on a machine with internet and pass DIR to --model")
DTYPES = ("auto", "float32", "float16", "bfloat16")
SCALES = ("A", "D")
SCORING = "sum_logprob"
MATERIAL_PREFIX = '{"material": "'
# Keys of the processor's output that carry one value per token (extended when candidates
# are appended: attention_mask with ones, the others — mm_token_type_ids, token_type_ids — with zeros).
_IMAGE_KEYS = ("pixel_values", "image_grid_thw", "pixel_values_videos", "video_grid_thw", "second_per_grid_ts")


def _bins(shore_bins: int | Sequence[Sequence[int]]) -> tuple[tuple[int, int], ...]:
    if isinstance(shore_bins, bool):
        raise UserError(f"shore_bins must be a bin width (int) or a list of [min, max] pairs, got {shore_bins!r}")
    if isinstance(shore_bins, int):
        if not 1 <= shore_bins <= 100:
            raise UserError(f"shore_bins width must lie in 1..100, got {shore_bins}")
        edges = list(range(0, 100, shore_bins)) + [100]
        return tuple((edges[i], edges[i + 1]) for i in range(len(edges) - 1))
    out = []
    try:
        for lo, hi in shore_bins:
            lo, hi = int(lo), int(hi)
            if not 0 <= lo <= hi <= 100:
                raise ValueError
            out.append((lo, hi))
    except (TypeError, ValueError):
        raise UserError(f"shore_bins must be [min, max] integer pairs with 0 <= min <= max <= 100, got {shore_bins!r}") from None
    if not out:
        raise UserError("shore_bins is empty")
    return tuple(out)


def _resolve_source(model: str) -> str:
    if not model:
        raise UserError(f"the local backend needs a model: {HINT}")
    local = Path(model).expanduser()
    if local.exists():
        if not (local / "config.json").is_file():
            raise UserError(f"model folder {local} has no config.json; {HINT}")
        return str(local)
    if model.startswith((".", "/", "~")) or model.count("/") > 1 or os.sep != "/" and os.sep in model:
        raise UserError(f"model folder {model} does not exist; {HINT}")
    return model  # a hub id: must already be in the local cache


def _check_kind(source: str) -> None:
    """A local folder must hold a model that AutoModelForImageTextToText loads (transformers
    is imported by now); another kind gets one line naming both, not a loading error."""
    if not Path(source).is_dir():
        return
    kind = model_folder_kind(source)
    try:
        from transformers.models.auto.modeling_auto import MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES as loadable
    except ImportError:
        return
    if kind is not None and kind.split()[0] not in loadable:
        raise UserError(f"model folder {source} holds a {kind} model; the local backend needs an image-text-to-text "
                        "model such as Qwen2.5-VL (qwen2_5_vl, Qwen2_5_VLForConditionalGeneration) or Qwen3-VL "
                        f"(qwen3_vl); {HINT}")


class LocalBackend:
    name = "local"
    identity_options = ("dtype", "shore_bins", "max_new_tokens")  # base.backend_identity
    identity_constants = {"scoring": SCORING}
    weights_are_local = True  # the identity carries a hash of the model folder

    def __init__(self, *, model: str, device: str | None = None, dtype: str = "auto",
                 shore_bins: int | Sequence[Sequence[int]] = 20, batch_size: int = 16,
                 max_new_tokens: int = 512, **_: Any):
        if dtype not in DTYPES:
            raise UserError(f"unknown dtype {dtype!r} (choose from {', '.join(DTYPES)})")
        if batch_size < 1:
            raise UserError(f"batch_size must be >= 1, got {batch_size}")
        self.model = model
        self.dtype = dtype
        self.bins = _bins(shore_bins)
        self.batch_size = int(batch_size)
        self.max_new_tokens = int(max_new_tokens)
        self.concurrency = 1
        self._lock = threading.Lock()
        source = _resolve_source(model)
        try:
            import torch
            from transformers import AutoModelForImageTextToText, AutoProcessor
        except ImportError as exc:
            raise UserError(f"the local backend needs torch, torchvision and transformers >= 4.57 "
                            f"(pip install 'physlabel[hf]'): {exc}") from None
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        _check_kind(source)
        self._torch = torch
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        torch_dtype: Any = "auto" if dtype == "auto" else getattr(torch, dtype)
        try:
            self.processor = AutoProcessor.from_pretrained(source, local_files_only=True)
            self.net = AutoModelForImageTextToText.from_pretrained(source, dtype=torch_dtype, local_files_only=True)
        except (OSError, ValueError, KeyError) as exc:
            first = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
            raise UserError(f"model {model!r} is not available locally ({first}); {HINT}") from None
        self.net.to(self.device).eval()
        self.tokenizer = self.processor.tokenizer
        pad = self.tokenizer.pad_token_id
        if pad is None:
            pad = self.tokenizer.eos_token_id if self.tokenizer.eos_token_id is not None else 0
        self.pad_id = int(pad)

    # -- protocol ---------------------------------------------------------------------------
    def params(self) -> dict[str, Any]:
        return {"dtype": self.dtype, "scoring": SCORING, "shore_bins": [list(b) for b in self.bins],
                "refine": {"max_new_tokens": self.max_new_tokens, "do_sample": False}}

    def complete(self, request: VLMRequest) -> Completion:
        start = time.perf_counter()
        with self._lock:
            try:
                if request.task == "query":
                    text, usage = self._query(request)
                else:
                    text, usage = self._generate(request)
            except VLMError:
                raise
            except self._torch.cuda.OutOfMemoryError as exc:
                raise VLMError("oom", f"out of GPU memory: {str(exc).splitlines()[0][:160]}") from None
            except RuntimeError as exc:
                raise VLMError("model_error", f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}") from None
        return Completion(text=text, usage=usage, latency_s=time.perf_counter() - start)

    # -- encoding ---------------------------------------------------------------------------
    def encode(self, request: VLMRequest) -> dict[str, Any]:
        """The processor's tensors for the conversation (the images in its first user turn),
        ending with the assistant turn's start."""
        from PIL import Image, UnidentifiedImageError

        pictures: list[dict[str, Any]] = []
        for i, data in enumerate(request.images):
            try:
                img = Image.open(io.BytesIO(data))
                img.load()
            except (UnidentifiedImageError, OSError) as exc:
                raise VLMError("bad_image", f"image {i} cannot be decoded: {exc}") from None
            pictures.append({"type": "image", "image": img.convert("RGB")})
        msgs = [{"role": role, "content": (pictures if with_images else []) + [{"type": "text", "text": text}]}
                for role, text, with_images in turns(request)]
        enc = self.processor.apply_chat_template(msgs, add_generation_prompt=True, tokenize=True,
                                                 return_dict=True, return_tensors="pt")
        return dict(enc)

    def _ids(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    # -- closed-set scoring -----------------------------------------------------------------
    def score_candidates(self, enc: dict[str, Any], prefix: str, candidates: Sequence[str],
                         suffix: str = "") -> list[float]:
        """Sum of log-probs of each `candidate + suffix` after the prompt and `prefix` (the
        answer text so far). Tokenised in context: `prefix + candidate + suffix` as one string,
        scored from the first token where any candidate differs from the bare prefix, so every
        score is the log-probability of the same span of text given the same tokens."""
        if not candidates:
            raise ValueError("no candidates to score")
        prompt = enc["input_ids"][0].tolist()
        base = self._ids(prefix)
        fulls = [self._ids(prefix + c + suffix) for c in candidates]

        def lcp(a: list[int], b: list[int]) -> int:
            n = 0
            for x, y in zip(a, b):
                if x != y:
                    break
                n += 1
            return n

        shared = min(lcp(base, f) for f in fulls)
        shared = min([shared] + [len(f) - 1 for f in fulls if len(f) > 0])  # every candidate scores >= 1 token
        start = len(prompt) + shared  # first scored position
        seqs = [prompt + f for f in fulls]
        scores: list[float] = []
        for b0 in range(0, len(seqs), self.batch_size):
            scores.extend(self._batch_scores(enc, seqs[b0:b0 + self.batch_size], len(prompt), start))
        return scores

    def _batch_scores(self, enc: dict[str, Any], seqs: list[list[int]], prompt_len: int, start: int) -> list[float]:
        """Sum of log-probs of tokens start.. of each sequence, in one right-padded forward pass.
        Only the logits from position start-1 on are computed (logits_to_keep): a full
        [batch, length, vocabulary] tensor would take gigabytes for a 150k-token vocabulary."""
        torch = self._torch
        n, width = len(seqs), max(len(s) for s in seqs)
        ids = torch.full((n, width), self.pad_id, dtype=torch.long)
        mask = torch.zeros((n, width), dtype=torch.long)
        for i, s in enumerate(seqs):
            ids[i, :len(s)] = torch.tensor(s, dtype=torch.long)
            mask[i, :len(s)] = 1
        inputs: dict[str, Any] = {"input_ids": ids, "attention_mask": mask}
        for key, value in enc.items():
            if key in ("input_ids", "attention_mask") or not torch.is_tensor(value):
                continue
            if key in _IMAGE_KEYS:  # one copy of the images per row
                inputs[key] = value.repeat(n, *([1] * (value.dim() - 1)))
            elif value.dim() == 2 and value.shape == (1, prompt_len):  # per-token: mm_token_type_ids, ...
                ext = torch.zeros((n, width), dtype=value.dtype)
                ext[:, :prompt_len] = value[0]
                inputs[key] = ext
            else:
                inputs[key] = value
        inputs = {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in inputs.items()}
        keep = width - (start - 1)  # logits at positions start-1 .. width-1
        targets = torch.full((n, keep - 1), 0, dtype=torch.long)
        valid = torch.zeros((n, keep - 1), dtype=torch.bool)
        for i, s in enumerate(seqs):
            targets[i, :len(s) - start] = torch.tensor(s[start:], dtype=torch.long)
            valid[i, :len(s) - start] = True
        with torch.inference_mode():
            logits = self.net(**inputs, logits_to_keep=keep).logits[:, -keep:-1, :]
            # token t is predicted by the logits at position t-1
            logp = torch.log_softmax(logits.float(), dim=-1)
            picked = logp.gather(-1, targets.to(logp.device)[..., None]).squeeze(-1).double().cpu()
        return [float(picked[i][valid[i]].sum()) for i in range(n)]

    def _query(self, request: VLMRequest) -> tuple[str, dict[str, int]]:
        vocabulary = list(request.choices.get("material") or [])
        if not vocabulary:
            raise VLMError("bad_request", "the local backend needs request.choices['material'] (the vocabulary)")
        enc = self.encode(request)
        probs = softmax(self.score_candidates(enc, MATERIAL_PREFIX, vocabulary, '"'))
        best = max(range(len(vocabulary)), key=lambda i: probs[i])
        material = vocabulary[best]
        answer = f'{MATERIAL_PREFIX}{material}", "shore_scale": "'
        scale_scores = self.score_candidates(enc, answer, SCALES, '"')
        scale = SCALES[max(range(len(SCALES)), key=lambda i: scale_scores[i])]
        answer += f'{scale}", "shore_min": '
        bin_scores = self.score_candidates(enc, answer, [f'{lo}, "shore_max": {hi}' for lo, hi in self.bins], ",")
        lo, hi = self.bins[max(range(len(self.bins)), key=lambda i: bin_scores[i])]
        text = json.dumps({"material": material, "shore_scale": scale, "shore_min": int(lo), "shore_max": int(hi),
                           "confidence": round(float(probs[best]), 6)})
        return text, {"prompt_tokens": int(enc["input_ids"].shape[1]), "completion_tokens": 0}

    # -- free generation (refine) -----------------------------------------------------------
    def _generate(self, request: VLMRequest) -> tuple[str, dict[str, int]]:
        torch = self._torch
        enc = self.encode(request)
        inputs = {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in enc.items()}
        n = int(enc["input_ids"].shape[1])
        with torch.inference_mode():
            out = self.net.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
        new = out[0, n:].tolist()
        text = self.tokenizer.decode(new, skip_special_tokens=True)
        return text, {"prompt_tokens": n, "completion_tokens": len(new)}


def softmax(scores: Sequence[float]) -> list[float]:
    top = max(scores)
    exps = [math.exp(s - top) for s in scores]
    total = sum(exps)
    return [e / total for e in exps]
