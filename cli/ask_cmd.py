"""`physlabel describe IMAGE... --checkpoint RUN` and `physlabel ask IMAGE --checkpoint RUN` (docs/ask.md)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from physlabel.cli.common import FiniteFloatRange, json_option, quiet_option
from physlabel.cli.predict_cmd import _fail_if, preprocess_option
from physlabel.cli.vlm_options import backend_options, pop_vlm_options, vlm_options

QUIT = ("", "quit", "exit", "q")


def _shared_options(f):
    options = [
        click.option("--checkpoint", "run", required=True, type=click.Path(file_okay=False),
                     help="A training run folder (physlabel train --out)."),
        preprocess_option,
        click.option("--segment-backend", type=click.Choice(["classical", "sam2"]), default=None,
                     help="Regions: the segment stage's segmenter [sam2 with --sam2-model, else classical]."),
        click.option("--sam2-model", default=None, metavar="PATH_OR_HUB_ID",
                     help="SAM2 weights: a local folder or a hub id already in the local cache (never downloaded)."),
        click.option("--cache", "cache_dir", default=None, type=click.Path(file_okay=False),
                     help="Folder of the model-call cache [OUT/cache]."),
        click.option("--mock-invent", type=FiniteFloatRange(0, 1), default=0.0, show_default=True,
                     help="mock: probability that an answer states a mass the table does not have."),
        vlm_options, json_option(), quiet_option,
    ]
    for option in reversed(options):
        f = option(f)
    return f


def _session(run, preprocess, segment_backend, sam2_model, cache_dir, out, mock_invent, prompt_version, opts):
    """(session, client) for the command's options; the backend (and an http server) is
    checked before any image is predicted."""
    from physlabel.ask.session import Session, build_client
    from physlabel.segment.sam2 import Sam2Config
    from physlabel.segment.stage import SegmentConfig

    vlm = pop_vlm_options(opts)
    options = backend_options(**vlm)
    if vlm["backend"] == "mock":
        options["invent"] = mock_invent
        click.echo("mock backend: answers come from the table, not a model", err=True)
    client = build_client(vlm["backend"], options, cache_dir or Path(out) / "cache", prompt_version)
    segment = SegmentConfig(backend=segment_backend, sam2=Sam2Config(model=sam2_model, device=vlm["device"] or "auto"))
    if segment.effective_backend == "sam2":
        from physlabel.segment.stage import get_backend

        get_backend(segment)  # a missing SAM2 model is one line before any prediction
    session = Session(run, segment=segment, device=vlm["device"] or "auto", preprocess=preprocess)
    return session, client


def _prepare(session, path, name, out):
    from physlabel.ask.session import write_subject

    subject, picture = session.prepare(path, name)
    write_subject(Path(out) / name, subject, picture)
    return subject


@click.command("describe")
@click.argument("images", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--out", "out", default="descriptions", show_default=True, type=click.Path(file_okay=False),
              help="One folder per image: caption.txt, describe.json, regions.json, regions.png.")
@click.option("--prompt-version", default="describe_v1", show_default=True, help="Template in prompts/.")
@_shared_options
def describe(images, out, prompt_version, run, preprocess, segment_backend, sam2_model, cache_dir, mock_invent,
             as_json, quiet, **opts):
    """Write a physical-composition caption of each image ("a mug: a ceramic body (Shore D
    90-95, 2.40 g/cm³) with ...; about 0.35 kg; grip lowest-force region: ...") from the
    model's predictions, the regions and a vision-language model, with the region table
    (JSON) and a picture of the numbered regions. Every physical number of the caption is
    checked against the table; numbers not in it are asked again once and otherwise
    marked, and out-of-range predictions are flagged. An image that fails is reported on
    its own line, the others go on, and the exit status is 1."""
    from physlabel.ask.caption import describe as caption_of
    from physlabel.errors import ItemError
    from physlabel.fsutil import atomic_write_json, atomic_write_text
    from physlabel.predict import output_names
    from physlabel.vlm.base import VLMError

    session, client = _session(run, preprocess, segment_backend, sam2_model, cache_dir, out, mock_invent,
                               prompt_version, opts)
    records, failed = [], 0
    for path, name in zip(images, output_names([Path(p) for p in images])):
        dest = Path(out) / name
        try:
            subject = _prepare(session, path, name, out)
            reply = caption_of(client, subject, prompt_version)
        except (ItemError, VLMError) as exc:
            failed += 1
            kind = f" ({exc.kind})" if isinstance(exc, VLMError) else ""
            click.echo(f"{path}: error{kind}: {exc}", err=True)
            records.append({"image": str(path), "error": str(exc)})
            continue
        atomic_write_text(dest / "caption.txt", reply.text + "\n")
        answer = reply.to_json()
        record = {"image": str(path), "out": str(dest), "caption": answer.pop("text"), **answer,
                  "model": client.identity, "prompt_version": prompt_version}
        atomic_write_json(dest / "describe.json", record)
        records.append(record)
        if not as_json:
            click.echo(f"{path}: {reply.text}" + ("" if quiet else f" -> {dest}"))
    if as_json:
        click.echo(json.dumps(records, indent=2, ensure_ascii=False))
    _fail_if(failed, len(images), "images")


@click.command("ask")
@click.argument("image", type=click.Path(dir_okay=False))
@click.option("--question", "questions", multiple=True, metavar="TEXT",
              help="A question (repeatable: asked in order, each with the earlier ones in context). "
                   "Without it, questions are read from the terminal until an empty line, quit or end of input.")
@click.option("--out", "out", default="conversations", show_default=True, type=click.Path(file_okay=False),
              help="The image's folder gets conversation.json, regions.json and regions.png.")
@click.option("--prompt-version", default="ask_v1", show_default=True, help="Template in prompts/.")
@_shared_options
def ask(image, questions, out, prompt_version, run, preprocess, segment_backend, sam2_model, cache_dir, mock_invent,
        as_json, quiet, **opts):
    """Answer questions about the object in IMAGE and its regions over several rounds, from
    the model's predictions (mass, friction, Shore hardness, Young's modulus, density, grip
    force per region) and a vision-language model that sees the image and the numbered
    regions. Every physical number of an answer is checked against the region table; one
    not in it is asked again once and otherwise marked "[ungrounded: ...]"."""
    from physlabel.ask.conversation import Conversation
    from physlabel.errors import ItemError
    from physlabel.fsutil import atomic_write_json
    from physlabel.predict import output_names
    from physlabel.vlm.base import VLMError

    session, client = _session(run, preprocess, segment_backend, sam2_model, cache_dir, out, mock_invent,
                               prompt_version, opts)
    name = output_names([Path(image)])[0]
    dest = Path(out) / name
    try:
        subject = _prepare(session, image, name, out)
    except ItemError as exc:
        click.echo(f"{image}: error: {exc}", err=True)
        raise click.exceptions.Exit(1)
    conversation = Conversation(client, subject, prompt_version)
    interactive = not questions
    if interactive and not quiet:
        click.echo(f"{image}: {len(subject.table['regions'])} regions (see {dest / 'regions.png'}); "
                   "ask a question, an empty line ends", err=True)
    pending = iter(questions) if questions else _read_questions(interactive and sys.stdin.isatty())
    failed = False
    for question in pending:
        try:
            reply = conversation.ask(question)
        except VLMError as exc:
            click.echo(f"{image}: error ({exc.kind}): {exc}", err=True)
            failed = True
            break
        atomic_write_json(dest / "conversation.json", {"image": str(image), "out": str(dest), "model": client.identity,
                                                         "prompt_version": prompt_version,
                                                         "turns": conversation.turns})
        if not as_json:
            if not interactive:
                click.echo(f"Q: {question}")
            click.echo(("A: " if not interactive else "") + reply.text)
    if as_json:
        click.echo(json.dumps({"image": str(image), "out": str(dest), "turns": conversation.turns}, indent=2,
                              ensure_ascii=False))
    if failed:
        raise click.exceptions.Exit(1)


def _read_questions(tty: bool):
    """Questions from standard input, one a line, until an empty line, quit or its end."""
    while True:
        if tty:
            click.echo("? ", nl=False, err=True)
        line = sys.stdin.readline()
        if not line or line.strip().lower() in QUIT:
            return
        yield line.strip()
