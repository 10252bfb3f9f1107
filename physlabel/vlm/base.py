"""What every vision-language backend takes and returns, and the registry that builds them.

Backends: `http` (OpenAI-compatible servers: vLLM, Ollama, llama.cpp, llama-cpp-python),
`local` (transformers, in-process) and `mock` (no model; for tests, benchmarks and for
measuring what refinement buys — its records say "mock": true).
"""
from __future__ import annotations

import base64
import hashlib
import inspect
from dataclasses import dataclass, field
from typing import Any, Protocol

from physlabel.errors import ServiceUnavailable, UserError

BACKENDS = ("http", "local", "mock")


class EncodedImage(bytes):
    """Encoded image bytes with their SHA-256 digest (the cache key's), computed once where
    the image is made (a panel worker process), and their base64 form (an HTTP body's),
    computed once on first use. A panel worker hands over the bytes and the digest only:
    the base64 form would more than double what crosses the pipe, and moving those bytes
    cost more than encoding them (benchmarks/bench_query.py; docs/scale.md). Plain bytes
    work wherever this does; the two are then computed on use."""

    @classmethod
    def of(cls, data: bytes) -> "EncodedImage":
        image = cls(data)
        image.sha256 = hashlib.sha256(data).digest()
        return image

    def __reduce__(self):
        return _encoded_image, (bytes(self), getattr(self, "sha256", None))


def _encoded_image(data: bytes, sha256: bytes | None) -> EncodedImage:
    image = EncodedImage(data)
    if sha256 is not None:
        image.sha256 = sha256
    return image


def image_sha256(image: bytes) -> bytes:
    return getattr(image, "sha256", None) or hashlib.sha256(image).digest()


def image_b64(image: bytes) -> bytes:
    b64 = getattr(image, "b64", None)
    if b64 is None:
        b64 = base64.b64encode(image)
        if isinstance(image, EncodedImage):  # a retry or a second turn sends it again
            image.b64 = b64
    return b64


@dataclass
class VLMRequest:
    images: list[bytes]  # encoded images, in the order the prompt names them
    prompt: str  # the last user turn
    schema: dict[str, Any] | None  # JSON schema of the answer; None: free text, sent unconstrained
    task: str  # "query" (one part), "refine" (a composite of all views), "ask" or "describe" (free text)
    mime: str = "image/jpeg"
    # Closed answer sets a scoring backend can rank instead of generating (task-specific).
    choices: dict[str, list[str]] = field(default_factory=dict)
    # Facts only the mock backend may read (ground truth, a stable item key). Never sent.
    hints: dict[str, Any] = field(default_factory=dict)
    # A conversation's turns before `prompt`: {"role": "system" | "user" | "assistant",
    # "content": text}. The images go with the first user turn (see `turns`).
    messages: list[dict[str, str]] = field(default_factory=list)


def turns(request: VLMRequest) -> list[tuple[str, str, bool]]:
    """(role, text, carries the images) of every turn, `prompt` last: what each backend
    formats in its own way. Only the first user turn carries the images, so a long
    conversation sends them once."""
    out, placed = [], False
    for message in [*request.messages, {"role": "user", "content": request.prompt}]:
        role = message["role"]
        if role not in ("system", "user", "assistant"):
            raise ValueError(f"unknown message role {role!r}")
        first_user = role == "user" and not placed
        placed = placed or first_user
        out.append((role, str(message["content"]), first_user))
    return out


@dataclass
class Completion:
    text: str
    usage: dict[str, int] = field(default_factory=dict)  # prompt_tokens, completion_tokens
    latency_s: float = 0.0
    attempts: int = 1
    mock: bool = False
    finish_reason: str | None = None  # "stop", "length" (the token budget ran out), ...


# Call failures that say nothing about the item (the server was down, slow or overloaded):
# the object fails as transient and the next run asks again.
TRANSIENT_KINDS = frozenset({"connection", "connection_refused", "timeout", "http_5xx", "http_429", "bad_response"})
# Call failures that say the setup is wrong, not the item: the server refused the client
# (HTTP 401, 403, 407: the API key) or has no such model or endpoint (404). Every call would
# fail alike, so the stage stops with one line (stop_on_setup_failure) and the objects stay
# to do for the next run. A 400, 413 or 422 refuses this one request: an item error.
SETUP_KINDS = frozenset({"http_auth", "http_not_found"})


def stop_on_setup_failure(kind: str | None, error: str | None) -> None:
    """Stop the stage (ServiceUnavailable: one line, nothing recorded against the object)
    when a call failed for a reason no object can get past."""
    if kind in SETUP_KINDS:
        raise ServiceUnavailable(f"{error}; finished objects are kept, rerun once it is fixed")


class VLMError(Exception):
    """A call that failed for good (after its retries). `kind` names the failure class."""

    def __init__(self, kind: str, message: str, attempts: int = 1):
        super().__init__(message)
        self.kind = kind
        self.attempts = attempts


class VLMBackend(Protocol):
    name: str
    model: str
    concurrency: int  # calls the backend can usefully take at once

    def params(self) -> dict[str, Any]: ...  # what determines an answer (goes into the cache key)

    def complete(self, request: VLMRequest) -> Completion: ...


def backend_class(name: str) -> type:
    """The class of a backend by name; its module imports nothing heavy at import time."""
    if name == "mock":
        from physlabel.vlm.mock import MockBackend
        return MockBackend
    if name == "http":
        from physlabel.vlm.http import HttpBackend
        return HttpBackend
    if name == "local":
        from physlabel.vlm.local import LocalBackend
        return LocalBackend
    raise UserError(f"unknown VLM backend {name!r} (choose from {', '.join(BACKENDS)})")


def build_backend(name: str, **options: Any) -> VLMBackend:
    """Build a backend by name; heavy dependencies (a model) are loaded only here."""
    return backend_class(name)(**options)


def backend_identity(name: str, options: dict[str, Any]) -> dict[str, Any]:
    """What determines a backend's answers, worked out from its options without building it
    (so a driver never loads a model to describe one): backend, model (with a hash of the
    weights for a local folder) and the generation settings each class lists in
    `identity_options`. Concurrency, time-outs, retries and rates are left out."""
    from physlabel.identity import model_identity

    cls = backend_class(name)
    signature = inspect.signature(cls.__init__).parameters
    value = lambda key: options[key] if key in options else signature[key].default
    params = {key: value(key) for key in cls.identity_options}
    params.update(getattr(cls, "identity_constants", {}))
    model = value("model") if "model" in signature and value("model") is not inspect.Parameter.empty else None
    ident = {"backend": name, "model": model, "params": params}
    if getattr(cls, "weights_are_local", False):
        ident.update(model_identity(model))
    return ident
