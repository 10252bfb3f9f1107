"""Physical-composition captions (`physlabel describe`): one grounded call per image with
prompts/describe_v1.txt, then every out-of-range flag of the table (the mass, and each
region the predictor flagged) noted after the caption whatever the model wrote, so a
caption never presents a doubtful number as plain fact."""
from __future__ import annotations

from typing import Any

from physlabel.ask.conversation import Reply, Subject, flag_note, grounded_call
from physlabel.ask.table import table_text
from physlabel.vlm.client import VLMClient
from physlabel.vlm.prompts import render


def table_flags(table: dict[str, Any]) -> list[str]:
    flags = [table["object"]["mass_flag"]] if table["object"].get("mass_flag") else []
    return flags + [row["flag"] for row in table["regions"] if row.get("flag")]


def describe(client: VLMClient, subject: Subject, prompt_version: str = "describe_v1") -> Reply:
    prompt = render(prompt_version, table=table_text(subject.table))
    reply = grounded_call(client, subject, "describe", prompt)
    reply.text = " ".join(reply.text.split()) + flag_note(table_flags(subject.table))
    return reply
