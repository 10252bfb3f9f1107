"""The local (transformers) backend on a tiny random Qwen2.5-VL built offline in a tmp folder."""
import io
import json
import math
import os

import pytest

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")

pytest.importorskip("torch")
pytest.importorskip("torchvision")
pytest.importorskip("tokenizers")
transformers = pytest.importorskip("transformers")
if not hasattr(transformers, "Qwen2_5_VLForConditionalGeneration"):
    pytest.skip("transformers without Qwen2.5-VL", allow_module_level=True)

from physlabel.errors import UserError  # noqa: E402
from physlabel.vlm.base import VLMRequest, build_backend  # noqa: E402
from physlabel.vlm.local import MATERIAL_PREFIX, LocalBackend, softmax  # noqa: E402
from physlabel.vlm.tiny import VOCAB, build_tiny_qwen  # noqa: E402
from physlabel.vlm.schema import ACCEPTED, LOW_CONFIDENCE, part_schema, validate_part_answer  # noqa: E402

QUERY_VOCAB = VOCAB + ["polycarbonate"]  # not in the tokenizer's training text: several tokens, so batches pad


@pytest.fixture(scope="module")
def backend(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiny_qwen25vl")
    build_tiny_qwen(folder)
    return LocalBackend(model=str(folder), device="cpu", max_new_tokens=8)


def panel_png(seed: int = 0) -> bytes:
    import numpy as np
    from PIL import Image

    rgb = np.random.default_rng(seed).integers(0, 255, (64, 192, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def query_request(seed: int = 0) -> VLMRequest:
    return VLMRequest(images=[panel_png(seed)], prompt=f"Choose the material from: {', '.join(QUERY_VOCAB)}.",
                      schema=part_schema(QUERY_VOCAB), task="query", mime="image/png",
                      choices={"material": QUERY_VOCAB})


def test_query_answer_is_schema_valid_and_deterministic(backend):
    first = backend.complete(query_request())
    checked = validate_part_answer(first.text, QUERY_VOCAB, 0.0)
    assert checked.status in (ACCEPTED, LOW_CONFIDENCE), checked.error
    answer = checked.answer
    assert answer["material"] in QUERY_VOCAB and answer["shore_scale"] in ("A", "D")
    assert (answer["shore_min"], answer["shore_max"]) in backend.bins
    assert first.usage["prompt_tokens"] > 0 and first.usage["completion_tokens"] == 0
    assert first.latency_s > 0
    assert backend.complete(query_request()).text == first.text


def test_confidence_is_normalised_probability_and_scores_match_unbatched(backend):
    import torch

    request = query_request(1)
    enc = backend.encode(request)
    scores = backend.score_candidates(enc, MATERIAL_PREFIX, QUERY_VOCAB, '"')
    probs = softmax(scores)
    assert math.isclose(sum(probs), 1.0, rel_tol=1e-9)
    answer = json.loads(backend.complete(request).text)
    assert answer["material"] == QUERY_VOCAB[max(range(len(QUERY_VOCAB)), key=lambda i: probs[i])]
    assert answer["confidence"] == pytest.approx(max(probs), abs=1e-5)

    # Independent recomputation of one candidate: unpadded forward of prompt + full answer text,
    # summing the log-probs of the tokens that differ from the bare prefix.
    cand = "polycarbonate"
    assert len(backend.tokenizer(cand, add_special_tokens=False)["input_ids"]) > 1
    prefix_ids = backend.tokenizer(MATERIAL_PREFIX, add_special_tokens=False)["input_ids"]
    full_ids = backend.tokenizer(MATERIAL_PREFIX + cand + '"', add_special_tokens=False)["input_ids"]
    shared = 0
    while shared < min(len(prefix_ids), len(full_ids)) and prefix_ids[shared] == full_ids[shared]:
        shared += 1
    prompt = enc["input_ids"][0].tolist()
    seq = torch.tensor([prompt + full_ids])
    inputs = {k: v for k, v in enc.items() if k not in ("input_ids", "attention_mask", "mm_token_type_ids")}
    inputs["input_ids"] = seq
    inputs["attention_mask"] = torch.ones_like(seq)
    if "mm_token_type_ids" in enc:
        inputs["mm_token_type_ids"] = torch.cat(
            [enc["mm_token_type_ids"], torch.zeros((1, len(full_ids)), dtype=enc["mm_token_type_ids"].dtype)], 1)
    with torch.no_grad():
        logp = torch.log_softmax(backend.net(**inputs).logits.float(), -1)[0]
    start = len(prompt) + min(shared, len(full_ids) - 1)
    # Every candidate is scored from the same (shortest shared) position; check that it is this one.
    all_shared = min(
        next((i for i, (x, y) in enumerate(zip(prefix_ids, f)) if x != y), min(len(prefix_ids), len(f)))
        for f in (backend.tokenizer(MATERIAL_PREFIX + c + '"', add_special_tokens=False)["input_ids"] for c in QUERY_VOCAB))
    assert all_shared == shared
    expected = sum(float(logp[t - 1, seq[0, t]]) for t in range(start, seq.shape[1]))
    assert scores[QUERY_VOCAB.index(cand)] == pytest.approx(expected, abs=1e-3)


def test_bins_option_and_params(backend):
    assert backend.name == "local" and backend.concurrency == 1
    params = backend.params()
    assert params["scoring"] == "sum_logprob" and params["dtype"] == "auto"
    assert params["shore_bins"] == [[0, 20], [20, 40], [40, 60], [60, 80], [80, 100]]
    with pytest.raises(UserError):
        LocalBackend(model=backend.model, shore_bins=[[50, 10]])


def test_refine_generates_text(backend):
    request = VLMRequest(images=[panel_png(2)], prompt="Check the labels. Answer with JSON.", schema={},
                         task="refine", mime="image/png")
    done = backend.complete(request)
    assert isinstance(done.text, str)
    assert 0 < done.usage["completion_tokens"] <= 8


def test_missing_model_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        build_backend("local", model=str(tmp_path / "nope"))
    with pytest.raises(UserError, match="no config.json"):
        LocalBackend(model=str(tmp_path))
    with pytest.raises(UserError, match="not available locally"):
        LocalBackend(model="nobody-xyz/not-a-cached-model")


def test_padded_batch_scores_equal_one_by_one(backend):
    enc = backend.encode(query_request(3))
    batched = backend.score_candidates(enc, MATERIAL_PREFIX, QUERY_VOCAB, '"')
    some = [0, 5, len(QUERY_VOCAB) - 1]  # the last one is several tokens long: the others are padded
    one_by_one = [backend.score_candidates(enc, MATERIAL_PREFIX, [QUERY_VOCAB[i]], '"')[0] for i in some]
    assert [batched[i] for i in some] == pytest.approx(one_by_one, abs=1e-4)


def test_qwen3_vl(tmp_path):
    if not hasattr(transformers, "Qwen3VLForConditionalGeneration"):
        pytest.skip("transformers without Qwen3-VL (needs >= 4.57.1)")
    build_tiny_qwen(tmp_path, "qwen3_vl")
    backend = LocalBackend(model=str(tmp_path), device="cpu", max_new_tokens=4)
    assert type(backend.net).__name__ == "Qwen3VLForConditionalGeneration"
    request = query_request(4)
    enc = backend.encode(request)
    assert "mm_token_type_ids" in enc  # extended with zeros for the candidates
    done = backend.complete(request)
    assert validate_part_answer(done.text, QUERY_VOCAB, 0.0).answer is not None
    batched = backend.score_candidates(enc, MATERIAL_PREFIX, QUERY_VOCAB, '"')
    some = [0, 5, len(QUERY_VOCAB) - 1]  # the last one is several tokens long: the others are padded
    one_by_one = [backend.score_candidates(enc, MATERIAL_PREFIX, [QUERY_VOCAB[i]], '"')[0] for i in some]
    assert [batched[i] for i in some] == pytest.approx(one_by_one, abs=1e-4)
    refined = backend.complete(VLMRequest(images=[panel_png(5)], prompt="Check.", schema={}, task="refine"))
    assert isinstance(refined.text, str)
