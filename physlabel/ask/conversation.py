"""Grounded model calls and multi-round conversations about one image.

`grounded_call` sends the image, the numbered regions and a prompt (with the conversation so
far) through the cached client, checks every physical number of the answer against the
table, and when one is not in the table asks once more, telling the model which numbers
were not (prompts/ground_retry_v1.txt). What is still ungrounded after that is marked in
the returned text ("[ungrounded: 1.2 kg]"). Both calls are cached: a rerun of the same
conversation makes no call.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from physlabel.ask.grounding import Grounding, check, mark
from physlabel.ask.table import table_text
from physlabel.vlm.base import VLMError, VLMRequest
from physlabel.vlm.client import CallResult, VLMClient
from physlabel.vlm.prompts import render

RETRY_PROMPT = "ground_retry_v1"


@dataclass
class Subject:
    """One predicted image, ready to be asked about."""

    name: str  # the output folder's name
    image: str
    table: dict[str, Any]  # table.build_table
    images: list[bytes]  # the image and the numbered regions, as sent
    mime: str = "image/jpeg"


@dataclass
class Reply:
    text: str  # what the user reads: the answer, ungrounded numbers marked, flags noted
    answer: str  # the model's last answer as it said it
    grounding: Grounding
    tries: list[dict[str, Any]] = field(default_factory=list)  # every call: text, grounding, cached, ...

    @property
    def grounded(self) -> bool:
        return self.grounding.ok

    def to_json(self) -> dict[str, Any]:
        return {"text": self.text, "answer": self.answer, "grounded": self.grounded,
                "retried": len(self.tries) > 1, "grounding": self.grounding.to_json(), "tries": self.tries}


def flag_note(flags: list[str]) -> str:
    return f" [flagged: {'; '.join(flags)}]" if flags else ""


def _call(client: VLMClient, request: VLMRequest) -> CallResult:
    result = client.ask(request)
    if result.text is None:
        raise VLMError(result.error_kind or "error", result.error or "the model call failed", result.attempts)
    return result


def grounded_call(client: VLMClient, subject: Subject, task: str, prompt: str,
                  messages: list[dict[str, str]] | None = None) -> Reply:
    """One answer, asked again once when it states numbers the table does not have."""
    messages = list(messages or [])
    hints = {"table": subject.table, "key": subject.name}
    request = VLMRequest(images=subject.images, mime=subject.mime, prompt=prompt, schema=None, task=task,
                         hints=hints, messages=messages)
    tries = []
    result = _call(client, request)
    grounding = check(result.text, subject.table)
    tries.append(_try(result, grounding))
    if not grounding.ok:
        retry = render(RETRY_PROMPT, numbers=", ".join(f'"{m.text}"' for m in grounding.ungrounded))
        again = VLMRequest(images=subject.images, mime=subject.mime, prompt=retry, schema=None, task=task,
                           hints={**hints, "retry": True},
                           messages=messages + [{"role": "user", "content": prompt},
                                                {"role": "assistant", "content": result.text}])
        result = _call(client, again)
        grounding = check(result.text, subject.table)
        tries.append(_try(result, grounding))
    return Reply(text=mark(result.text, grounding), answer=result.text, grounding=grounding, tries=tries)


def _try(result: CallResult, grounding: Grounding) -> dict[str, Any]:
    out = {"text": result.text, "ungrounded": [m.text for m in grounding.ungrounded], "cached": result.cached,
           "attempts": result.attempts, "latency_s": round(result.latency_s, 4)}
    if result.mock:
        out["mock"] = True
    if result.finish_reason:
        out["finish_reason"] = result.finish_reason
    return out


class Conversation:
    """Questions about one image over several rounds; every earlier question and answer is
    sent with the next question. The table goes in a system turn, the images with the
    first question."""

    def __init__(self, client: VLMClient, subject: Subject, prompt_version: str = "ask_v1"):
        self.client, self.subject = client, subject
        self.system = render(prompt_version, table=table_text(subject.table))
        self.history: list[dict[str, str]] = []
        self.turns: list[dict[str, Any]] = []

    def ask(self, question: str) -> Reply:
        question = question.strip()
        reply = grounded_call(self.client, self.subject, "ask", question,
                              [{"role": "system", "content": self.system}] + self.history)
        # the predictor's doubts about the numbers it quoted
        reply.text += flag_note(reply.grounding.flags)
        self.history += [{"role": "user", "content": question}, {"role": "assistant", "content": reply.text}]
        self.turns.append({"question": question, **reply.to_json()})
        return reply
