"""`physlabel ask` / `describe`: the region table, the grounding check, conversations, the
mock and HTTP backends end to end."""
import json
import re

import cv2
import numpy as np
import pytest

from physlabel.ask.caption import describe
from physlabel.ask.conversation import Conversation, Subject
from physlabel.ask.grounding import check, mark
from physlabel.ask.session import build_client
from physlabel.ask.table import build_table, table_text
from physlabel.material_table import load_table
from physlabel.predict import G, Prediction, check_ranges
from physlabel.vlm.base import VLMRequest
from physlabel.vlm.cache import cache_key
from physlabel.vlm.fake_server import FakeVLMServer
from physlabel.vlm.http import FREE_TEXT_TOKENS

H, W = 40, 60
WIDE = {"friction": [0.0, 2.0], "shore": [0, 200], "youngs_modulus": [1.0, 1e13], "density": [1.0, 1e5],
        "mass_kg": [0.01, 100.0]}


def _prediction(ranges, mass=0.35):
    """Two regions with known values: region 1 (70 %) a hard, dense plastic-like part, region 2
    (30 %) rubber; every property a ramp across the region, so its spread is known."""
    mask = np.zeros((H, W), bool)
    mask[5:35, 5:55] = True
    regions = np.zeros((H, W), np.int32)
    regions[5:35, 5:40], regions[5:35, 40:55] = 1, 2
    maps = {k: np.full((H, W), np.nan, np.float32) for k in ("friction", "shore", "youngs_modulus", "density")}
    for k, one, two in [("friction", (0.40, 0.50), (0.75, 0.85)), ("shore", (188, 196), (55, 65)),
                        ("youngs_modulus", (2.9e9, 3.5e9), (2e6, 4e6)), ("density", (2300, 2500), (1050, 1150))]:
        maps[k][5:35, 5:40] = np.tile(np.linspace(*one, 35), (30, 1))
        maps[k][5:35, 40:55] = np.tile(np.linspace(*two, 15), (30, 1))
    clamped, report, warnings = check_ranges(maps, mask, mass, ranges)
    report["warnings"] = warnings
    pred = Prediction(maps=maps, mask=mask, mass_kg=clamped, mass_raw_kg=mass, out_of_range=report,
                      preprocess={"mode": "pad"})
    return pred, regions


@pytest.fixture(scope="module")
def table():
    pred, regions = _prediction(WIDE)
    return build_table(pred, regions, load_table(), WIDE)[0]


def _subject(table):
    picture = np.full((H, W, 3), 200, np.uint8)
    ok, buf = cv2.imencode(".png", picture)
    return Subject(name="thing", image="thing.png", table=table, images=[buf.tobytes(), buf.tobytes()],
                   mime="image/png")


def _mock_client(tmp_path, invent=0.0):
    return build_client("mock", {"invent": invent}, tmp_path / "cache", "ask_v1")


# --- the table ------------------------------------------------------------------------------

def test_table_has_medians_spreads_materials_and_grip_force(table):
    r1, r2 = table["regions"]
    assert (r1["region"], r2["region"]) == (1, 2) and r1["area_share"] == pytest.approx(0.7)
    assert r1["friction"]["median"] == pytest.approx(0.45, abs=2e-3)
    assert r1["friction"]["p10"] == pytest.approx(0.41, abs=3e-3) and r1["friction"]["p90"] == pytest.approx(0.49, abs=3e-3)
    assert r2["nearest_material"] == "rubber"
    assert r1["grip_force"]["median"] == pytest.approx(0.35 * G / (2 * 0.45), rel=1e-2)
    assert table["object"]["mass_kg"] == pytest.approx(0.35) and table["object"]["lowest_force_region"] == 2
    assert table["object"]["mass_flag"] is None and not r1["flags"] and not r2["flags"]
    text = table_text(table)
    assert "region 1:" in text and "Shore D 92 [D 89–95]" in text and "2.40 g/cm³" in text and "0.350 kg" in text


def test_out_of_range_mass_and_region_are_flagged_in_the_table_and_the_caption(tmp_path):
    ranges = {**WIDE, "density": [1000.0, 2000.0], "mass_kg": [0.05, 0.3]}
    pred, regions = _prediction(ranges)
    table = build_table(pred, regions, load_table(), ranges)[0]
    assert table["object"]["mass_kg"] == pytest.approx(0.3) and table["object"]["mass_clamped"]
    assert "clamped from 0.350 kg" in table["object"]["mass_flag"]
    assert [f["property"] for f in table["regions"][0]["flags"]] == ["density"] and not table["regions"][1]["flags"]
    reply = describe(_mock_client(tmp_path), _subject(table))
    assert reply.grounded
    note = reply.text.split("[flagged: ")[1]
    assert "mass outside the training range" in note
    assert "region 1 outside the training range: density 100% of its pixels" in note
    assert "region 2" not in note


# --- grounding ------------------------------------------------------------------------------

def test_grounding_accepts_the_tables_numbers_in_every_unit(table):
    text = ("It weighs about 0.35 kg (350 g). Region 1 is a hard shell, Shore D 92, with a density of 2.40 g/cm³ "
            "(2400 kg/m³), Young's modulus 3.2 GPa or 3200 MPa, friction coefficient 0.45 and Shore D 90–95 across it; "
            "region 2 is rubber with μ 0.80, hardness 60, density 1.1 and a grip force of 2.15 N. The lowest grip "
            "force is 2.15 newtons. Region 1 covers 70 % of the 2 regions; a two-finger pinch F = m g / (2 μ) with "
            "g = 9.81 m/s².")
    g = check(text, table)
    assert g.ok, [(m.text, m.reason) for m in g.ungrounded]
    checked = [m.text for m in g.mentions]
    assert "0.35 kg" in checked and "350 g" in checked and "D 90–95" in checked and "1.1" in checked
    assert not any("70" in t or t == "2" for t in checked)  # percentages, counts, region numbers: not physical
    assert mark(text, g) == text


@pytest.mark.parametrize("text", [
    "The mug looks ceramic (region 1), with a Shore D hardness of 92 (range D 89–95) and a density of about "
    "2.4 g/cm³. The handle (region 2) is softer, Shore A 60, with the highest friction (μ ≈ 0.80).",
    "**Mass:** 0.35 kg\n- Region 1: Shore hardness: 92, friction: 0.45, E = 3.2 × 10⁹ Pa, ρ = 2,400 kg/m³",
    "a 0.35-kg mug; density 1.1 g per cubic centimetre in region 2; D89–D95 on region 1; between 0.41 and 0.49",
    "| region | material | friction | Shore |\n|---|---|---|---|\n| 1 | plastic | 0.45 | D 92 |\n| 2 | rubber | 0.80 | A 60 |",
])
def test_grounding_reads_model_style_text(table, text):
    g = check(text, table)
    assert g.ok and len(g.mentions) >= 4, [(m.text, m.reason) for m in g.mentions]


@pytest.mark.parametrize("claim, reason", [
    ("- Region 1: Shore hardness: 92\n- Region 2: Shore hardness: 70", "not a number of region 2"),
    ("Its friction lies between 0.41 and 0.62.", "not a range"),
    ("The object weighs 1.2 kg.", "not a number of the table"),
    ("It weighs 0.38 kg.", "not a number"),  # 8.6 % off: outside the 5 %
    ("Region 1 has a density of 7.8 g/cm³.", "not a number of region 1"),
    ("Region 2 has a density of 2.40 g/cm³.", "matches region 1"),  # misattributed
    ("Region 1 reads Shore D 80–95.", "not a range"),
    ("The handle is 12 cm long.", "the table has no length"),
    ("Its stiffness is 45 GPa.", "not a number"),
    ("The friction is 0.62.", "not a number"),
])
def test_grounding_catches_numbers_not_in_the_table(table, claim, reason):
    g = check(claim, table)
    assert not g.ok and reason in g.ungrounded[0].reason
    assert f"[ungrounded: {g.ungrounded[0].text}]" in mark(claim, g)


def test_grounding_tolerance_is_five_percent_or_the_rounding(table):
    assert check("about 0.36 kg", table).ok  # 2.9 % off the table's 0.350 kg
    assert check("around 340 g", table).ok
    assert not check("around 330 g", table).ok  # 5.7 %
    assert check("Shore D 90", table).ok and check("friction 0.41 to 0.49", table).ok


# --- the cache key and backend requests -----------------------------------------------------

def test_cache_key_includes_the_conversation_and_keeps_single_turn_keys():
    base = dict(images=[b"x"], prompt="q", prompt_version="ask_v1", backend="mock", model="m", params={})
    assert cache_key(**base) == cache_key(**base, messages=[])
    one = cache_key(**base, messages=[{"role": "user", "content": "a"}])
    two = cache_key(**base, messages=[{"role": "user", "content": "b"}])
    assert len({cache_key(**base), one, two}) == 3


@pytest.mark.parametrize("dialect", ["openai", "vllm", "llamacpp", "llama-cpp-python", "ollama"])
def test_http_conversation_is_sent_whole_and_unconstrained(tmp_path, table, dialect):
    """Every dialect: the system turn with the table, earlier turns in order, the images once
    (with the first question), no answer constraint and the free-text token budget."""
    mass = re.compile(r"object: mass (\S+ kg)")

    def answer(body):  # a scripted model that quotes the table it was given
        system = body["messages"][0]["content"]
        return f"It weighs {mass.search(system).group(1)}." if body["messages"][0]["role"] == "system" else "?"

    with FakeVLMServer(answer_fn=answer, models=("m",)) as server:
        client = build_client("http", {"url": server.url, "model": "m", "dialect": dialect}, None, "ask_v1")
        chat = Conversation(client, _subject(table))
        first, second = chat.ask("How heavy is it?"), chat.ask("And in grams?")
        bodies = server.requests
    assert first.grounded and second.grounded and first.text == "It weighs 0.350 kg."
    assert len(bodies) == 2
    body = bodies[1]
    assert [m["role"] for m in body["messages"]] == ["system", "user", "assistant", "user"]
    assert body["messages"][2]["content"] == "It weighs 0.350 kg."
    for key in ("response_format", "structured_outputs", "guided_regex", "grammar", "format"):
        assert key not in body
    if dialect == "ollama":
        assert [bool(m.get("images")) for m in body["messages"]] == [False, True, False, False]
        assert body["options"]["num_predict"] == FREE_TEXT_TOKENS
    else:
        with_images = [isinstance(m["content"], list) for m in body["messages"]]
        assert with_images == [False, True, False, False]
        assert [c["type"] for c in body["messages"][1]["content"]] == ["text", "image_url", "image_url"]
        assert body["max_tokens"] == FREE_TEXT_TOKENS


def test_scripted_invented_mass_is_retried_once_then_marked(tmp_path, table):
    with FakeVLMServer(answer_fn=lambda body: "It weighs about 2.5 kg and is mostly plastic.") as server:
        client = build_client("http", {"url": server.url, "model": "m"}, tmp_path / "cache", "ask_v1")
        reply = Conversation(client, _subject(table)).ask("How heavy is it?")
        bodies = list(server.requests)
    assert len(bodies) == 2 and not reply.grounded
    assert reply.text == "It weighs about [ungrounded: 2.5 kg] and is mostly plastic."
    retry = bodies[1]["messages"]
    assert retry[-2] == {"role": "assistant", "content": "It weighs about 2.5 kg and is mostly plastic."}
    assert '"2.5 kg"' in retry[-1]["content"] and "not in the table" in retry[-1]["content"]
    assert [t["ungrounded"] for t in reply.tries] == [["2.5 kg"], ["2.5 kg"]]


def test_a_retry_that_corrects_the_number_is_grounded(tmp_path, table):
    def answer(body):
        corrected = "not in the table" in json.dumps(body["messages"][-1])
        return "It weighs about 0.35 kg." if corrected else "It weighs about 1.7 kg."

    with FakeVLMServer(answer_fn=answer) as server:
        client = build_client("http", {"url": server.url, "model": "m"}, tmp_path / "cache", "ask_v1")
        reply = Conversation(client, _subject(table)).ask("How heavy is it?")
    assert reply.grounded and reply.text == "It weighs about 0.35 kg." and len(reply.tries) == 2


# --- the mock backend and conversations -----------------------------------------------------

def test_mock_conversation_keeps_earlier_turns_in_context(tmp_path, table):
    chat = Conversation(_mock_client(tmp_path), _subject(table))
    made = chat.ask("What is it made of?")
    assert "region 1 plastic (70%), region 2 rubber (30%)" in made.text
    grip = chat.ask("Where should a robot grip it?")  # "it" is the object, not a region named before
    assert grip.text.startswith("Grip it at region 2") and "2.15 N" in grip.text and grip.grounded
    follow = chat.ask("How hard is that region?")  # "that region": region 2, from the answer before
    assert follow.text.startswith("Region 2 (rubber") and "Shore A 60" in follow.text and follow.grounded
    assert [t["question"] for t in chat.turns] == ["What is it made of?", "Where should a robot grip it?",
                                                  "How hard is that region?"]
    fresh = Conversation(_mock_client(tmp_path), _subject(table)).ask("How hard is that region?")
    assert not fresh.text.startswith("Region 2")  # without the first turn there is no "that region"


def test_mock_invented_mass_is_caught_and_cached(tmp_path, table):
    reply = Conversation(_mock_client(tmp_path, invent=1.0), _subject(table)).ask("How heavy is it?")
    assert not reply.grounded and len(reply.tries) == 2
    assert "The object weighs about 0.350 kg." in reply.text and re.search(r"\[ungrounded: \d+\.\d+ kg\]", reply.text)
    again = Conversation(_mock_client(tmp_path, invent=1.0), _subject(table)).ask("How heavy is it?")
    assert again.text == reply.text and all(t["cached"] for t in again.tries)
    honest = Conversation(_mock_client(tmp_path), _subject(table)).ask("How heavy is it?")
    assert honest.grounded and not honest.tries[0]["cached"]  # another backend setting, another cache entry


def test_local_backend_sends_the_conversation_with_the_images_in_the_first_question(tmp_path, table):
    transformers = pytest.importorskip("transformers")
    pytest.importorskip("torchvision")
    if not hasattr(transformers, "Qwen2_5_VLForConditionalGeneration"):
        pytest.skip("transformers without Qwen2.5-VL")
    from physlabel.vlm.local import LocalBackend
    from physlabel.vlm.tiny import build_tiny_qwen

    build_tiny_qwen(tmp_path / "qwen")
    local = LocalBackend(model=str(tmp_path / "qwen"), device="cpu", max_new_tokens=6)
    from physlabel.vlm.client import VLMClient

    chat = Conversation(VLMClient(local, None, prompt_version="ask_v1", answer_retries=0), _subject(table))
    for question in ("How heavy is it?", "And region 2?"):
        assert isinstance(chat.ask(question).answer, str)
    request = VLMRequest(images=_subject(table).images, mime="image/png", prompt="third", schema=None, task="ask",
                         messages=[{"role": "system", "content": chat.system}] + chat.history)
    text = local.tokenizer.decode(local.encode(request)["input_ids"][0])
    turns = re.findall(r"<\|im_start\|>(\w+)\n", text)
    assert turns == ["system", "user", "assistant", "user", "assistant", "user", "assistant"]
    starts = [m.start() for m in re.finditer(r"<\|im_start\|>", text)]
    vision = [m.start() for m in re.finditer(r"<\|vision_start\|>", text)]
    assert len(vision) == 2 and all(starts[1] < v < starts[2] for v in vision)  # both images, first question only
    assert "How heavy is it?" in text and text.rstrip().endswith("<|im_start|>assistant")


def test_sam2_regions_come_from_the_segment_stages_backend(monkeypatch, table):
    """--segment-backend sam2: the segment stage's SAM2 backend and its clean-up make the regions."""
    from physlabel.predict import regions_of
    from physlabel.segment import stage
    from physlabel.segment.postprocess import masks_to_labels
    from physlabel.segment.sam2 import Sam2Config

    cfg = stage.SegmentConfig(sam2=Sam2Config(model="stub-sam2"))
    left = np.zeros((H, W), bool)
    left[:, :35] = True  # 30 of the object's 50 columns: the larger part, region 1
    calls = []

    def fake_sam2(rgb, fg, depth=None):
        calls.append(rgb.shape)
        return masks_to_labels([left & fg, ~left & fg], [0.9, 0.8], fg)

    monkeypatch.setitem(stage._BACKEND_CACHE, ("sam2", cfg.sam2), fake_sam2)
    pred, _ = _prediction(WIDE)
    rgb = np.full((H, W, 3), 128, np.uint8)
    parts = regions_of(rgb, pred.mask, cfg)
    assert calls == [(H, W, 3)]
    assert set(np.unique(parts[pred.mask])) == {1, 2} and (parts[:, :35][pred.mask[:, :35]] == 1).all()
    sam2_table = build_table(pred, parts, load_table(), WIDE, segmenter=cfg.effective_backend)[0]
    assert sam2_table["segmenter"] == "sam2" and [r["area_share"] for r in sam2_table["regions"]] == [0.6, 0.4]


def test_grounding_mentions_never_overlap_and_marks_keep_the_text(table):
    """Units with digits ("cm^3", "10^9"), scales on either side ("92 Shore D 2.4") and clause
    ends between them: every number is read once, and marking only inserts marks."""
    import random

    tokens = ["0.35", "kg", "g", "Shore", "D", "A", "92", "–", "to", "and", "between", "region", "2", "(1)", "%", ".",
              "μ", "friction", "density", "2.4", "g/cm³", "GPa", "×", "10^9", "e9", "N", "\n", "2,400", "(D)", "m/s²",
              "9.81", "cm", "ml", "hardness", "mass", "3", "D90", "Shore D", "cm3", "^3", "e-3", "e999"]
    rng = random.Random(0)
    for _ in range(1500):
        text = "".join(rng.choice(tokens) + rng.choice(["", " "]) for _ in range(rng.randint(1, 20)))
        g = check(text, table)
        spans = sorted((m.start, m.end) for m in g.mentions)
        assert all(s < e for s, e in spans) and all(a[1] <= b[0] for a, b in zip(spans, spans[1:])), text
        assert re.sub(r"\[ungrounded: ([^\]]*)\]", r"\1", mark(text, g)) == text
