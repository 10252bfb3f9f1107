"""OpenAI-compatible chat completions over HTTP, with each server's structured-output dialect.

Dialects (facts: docs/query.md). Where the server can, the answer is constrained to its
compact JSON form (vlm/constrain.py), which leaves no whitespace for a model to loop on:
- `vllm`: /v1/chat/completions with `structured_outputs: {regex}` (`guided_regex` before
  vLLM 0.10.2);
- `llamacpp` (llama-server) and `llama-cpp-python`: /v1/chat/completions with a GBNF
  `grammar`;
- `openai`: response_format json_schema (strict), which OpenAI's own API decodes compactly;
- `ollama`: native /api/chat with `format: SCHEMA` and images as base64 strings.
max_tokens is sized from the schema (the longest compact answer) unless given.
Retries with exponential backoff and full jitter on connection errors, timeouts, truncated
or non-JSON bodies, 5xx and 429 (Retry-After honoured); a shared requests-per-second cap.
An answer that refuses the client (401, 403, 407) or has no such model or endpoint (404)
is a setup failure (base.SETUP_KINDS), not the item's; other 4xx refuse that one request.
The API key comes from an environment variable (else the URL's user:password, sent as
Basic auth) and is never logged, stored or cached: every message that could show it (a
server's echo of the request, the URL) passes through physlabel/redact.py.
"""
from __future__ import annotations

import base64
import email.utils
import logging
import os
import random
import re
import threading
import time
import uuid
from typing import Any, Iterable
from urllib.parse import unquote, urlsplit

import json

from physlabel.errors import ServiceUnavailable, UserError
from physlabel.redact import redact, redact_url
from physlabel.vlm.base import SETUP_KINDS, Completion, VLMError, VLMRequest, image_b64, turns
from physlabel.vlm.constrain import compact_regex, gbnf, token_budget
from physlabel.vlm.transport import ConnectionRefused, Transport, TransportError, TransportTimeout

log = logging.getLogger(__name__)
DIALECTS = ("openai", "vllm", "llamacpp", "llama-cpp-python", "ollama")
DEFAULT_KEY_ENV = "PHYSLABEL_API_KEY"
# Calls in a row that found no server at all: past this the stage stops with one line
# instead of failing every remaining object one by one.
MAX_CONSECUTIVE_REFUSALS = 20
FREE_TEXT_TOKENS = 1024  # max_tokens of an answer without a schema (ask, describe) unless given
AUTH_STATUSES = (401, 403, 407)  # the server (or a proxy) refuses this client: the key, not the item


class RateLimiter:
    """At most `rps` request starts per second across threads (None = unlimited)."""

    def __init__(self, rps: float | None):
        self.interval = 1.0 / rps if rps else 0.0
        self._next = time.monotonic()
        self._lock = threading.Lock()

    def wait(self) -> None:
        if not self.interval:
            return
        with self._lock:
            now = time.monotonic()
            start = max(now, self._next)
            self._next = start + self.interval
        if start > now:
            time.sleep(start - now)


def retry_after_seconds(value: str | None) -> float | None:
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        return max(0.0, when.timestamp() - time.time())


class HttpBackend:
    name = "http"
    identity_options = ("dialect", "temperature", "max_tokens")  # base.backend_identity

    def __init__(self, *, url: str, model: str, dialect: str = "openai", api_key_env: str = DEFAULT_KEY_ENV,
                 concurrency: int = 8, connect_timeout: float = 10.0, read_timeout: float = 120.0,
                 max_retries: int = 4, backoff_base: float = 0.5, backoff_max: float = 30.0,
                 rps: float | None = None, max_tokens: int | None = None, temperature: float = 0.0, **_: Any):
        if dialect not in DIALECTS:
            raise UserError(f"unknown server dialect {dialect!r} (choose from {', '.join(DIALECTS)})")
        if not url or not url.startswith(("http://", "https://")):
            raise UserError(f"--url must be an http(s) URL of the server, got {redact(str(url))!r}")
        if not model:
            raise UserError("--model is required with --backend http (the server's model name)")
        base = url.rstrip("/")
        self.base_url = base[:-3] if base.endswith("/v1") else base  # with any user:password: requests only
        self.shown_url = redact_url(self.base_url)  # what messages name
        self._basic = basic_credentials(self.base_url)  # once: the header is built for every request
        self.model, self.dialect = model, dialect
        self.concurrency = max(1, int(concurrency))
        self.timeout = (connect_timeout, read_timeout)
        self.max_retries, self.backoff_base, self.backoff_max = max_retries, backoff_base, backoff_max
        self.max_tokens, self.temperature = max_tokens, temperature
        self.api_key_env = api_key_env
        self._limiter = RateLimiter(rps)
        self._http = Transport(connect_timeout=connect_timeout, read_timeout=read_timeout)
        self._http_lock = threading.Lock()
        self._refusals = 0  # consecutive calls that ended refused (no server listening)
        # the first answer that said the setup is wrong (key refused, no such model): the calls
        # still queued fail with it at once instead of each asking the server again
        self._setup_failure: VLMError | None = None
        self._vllm_legacy: bool | None = None  # vLLM before 0.10.2 knows guided_regex only
        self._image_token = f"@physlabel-image-{uuid.uuid4().hex}-"  # stands for an image in the JSON body
        self._image_slot = re.compile(re.escape(self._image_token) + r"(\d+)@")

    def params(self) -> dict[str, Any]:
        return {"dialect": self.dialect, "temperature": self.temperature, "max_tokens": self.max_tokens}

    def check_server(self) -> None:
        """Before the first call: the server answers and serves the named model (one line,
        ServiceUnavailable, if not). llama.cpp servers answer with whatever model they
        loaded whatever the request names, so for them only the answer is checked."""
        url = f"{self.base_url}/api/tags" if self.dialect == "ollama" else f"{self.base_url}/v1/models"
        where = f"the model server at {self.shown_url}"
        try:
            resp = self._http.request("GET", url, headers=self._headers(), read_timeout=min(self.timeout[1], 30.0))
        except ConnectionRefused:
            raise ServiceUnavailable(f"{where} refuses connections (is it running? check --url)") from None
        except TransportTimeout:
            raise ServiceUnavailable(f"{where} did not answer within {min(self.timeout[1], 30.0):g} s") from None
        except TransportError as exc:
            raise ServiceUnavailable(f"cannot reach {where} ({type(exc).__name__})") from None
        if resp.status in AUTH_STATUSES:
            raise ServiceUnavailable(f"{where} refused the API key (HTTP {resp.status}); set ${self.api_key_env}")
        if resp.status != 200:
            raise ServiceUnavailable(f"{where} answered HTTP {resp.status} to {redact(url)}")
        try:
            body = json.loads(resp.data)
            entries = body["models"] if self.dialect == "ollama" else body["data"]
            served = [str(m.get("name") or m.get("model") or m.get("id")) for m in entries]
        except (ValueError, KeyError, TypeError, AttributeError):
            raise ServiceUnavailable(f"{where} is not an OpenAI-compatible server ({redact(url)} gave no model list)") from None
        if self.dialect in ("llamacpp", "llama-cpp-python") or self.model in served:
            return
        if self.dialect == "ollama" and f"{self.model}:latest" in served:
            return
        shown = ", ".join(served[:8]) + (", ..." if len(served) > 8 else "") if served else "none"
        raise ServiceUnavailable(f"{where} does not serve model {self.model!r} (it serves: {shown}); check --model")

    def _count_refusal(self, refused: bool) -> None:
        with self._http_lock:
            self._refusals = self._refusals + 1 if refused else 0
            stop = self._refusals >= MAX_CONSECUTIVE_REFUSALS
        if stop:
            raise ServiceUnavailable(f"the model server at {self.shown_url} refused {MAX_CONSECUTIVE_REFUSALS} calls "
                                     "in a row (it stopped?); finished objects are kept, rerun when it is back")

    def __getstate__(self):  # connections and locks are rebuilt in the receiving process
        state = dict(self.__dict__)
        state.update(_http_lock=None, _setup_failure=None,
                     _limiter=RateLimiter(1.0 / self._limiter.interval if self._limiter.interval else None))
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._http_lock = threading.Lock()

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.api_key_env)  # read per call, never kept on the object
        if key:  # the key wins over the URL's user:password
            headers["Authorization"] = f"Bearer {key}"
        elif self._basic:
            headers["Authorization"] = f"Basic {self._basic}"
        return headers

    def _secrets(self) -> list[str]:
        """Every form in which this client's credentials go out, for redact: the key's
        value, the URL's password (or its user, when that alone is the token) and the Basic
        header a server may echo."""
        parts = urlsplit(self.base_url)
        secret = parts.password if parts.password is not None else parts.username
        return [s for s in (os.environ.get(self.api_key_env), secret, secret and unquote(secret), self._basic) if s]

    def _server_message(self, body: bytes) -> str:
        return server_message(body, self._secrets())

    def _refused(self, status: int, body: bytes, url: str, attempt: int) -> VLMError:
        """The error of a 4xx answer (not 429): the setup's (the key refused; no such model or
        endpoint), which stops the stage, or this request's (too large, a bad image)."""
        said = self._server_message(body)
        if status in AUTH_STATUSES:
            return VLMError("http_auth", f"the model server at {self.shown_url} refused the request (HTTP {status}{said}); "
                                         f"check ${self.api_key_env} (--api-key-env) and --url", attempt)
        if status == 404:
            return VLMError("http_not_found", f"the model server at {self.shown_url} answered HTTP 404{said} to "
                                              f"{urlsplit(url).path} (no such model or endpoint); check --model, --url "
                                              "and --dialect", attempt)
        return VLMError("http_4xx", f"request refused (HTTP {status}{said})", attempt)

    # --- payloads per dialect -------------------------------------------------------------
    def _budget(self, schema: dict[str, Any] | None) -> int:
        """max_tokens: as given, else the longest compact answer the schema allows."""
        if self.max_tokens is not None:
            return self.max_tokens
        if schema is None:
            return FREE_TEXT_TOKENS
        try:
            return token_budget(schema)
        except (ValueError, KeyError):
            return 256

    def _constraint(self, req: VLMRequest) -> dict[str, Any]:
        """The request fields that constrain the answer to its compact JSON form where the
        server can (no free whitespace to loop on), else its JSON schema; a free-text
        request (no schema) is sent without any."""
        schema = req.schema
        if schema is None:
            return {}
        try:
            if self.dialect == "vllm":
                regex = compact_regex(schema)
                return {"guided_regex": regex} if self._is_legacy_vllm() else {"structured_outputs": {"regex": regex}}
            if self.dialect in ("llamacpp", "llama-cpp-python"):
                return {"grammar": gbnf(schema)}  # alone: llama-server refuses a grammar beside a schema
        except (ValueError, KeyError):
            pass  # a schema outside the compact subset keeps the server's JSON-schema mode
        if self.dialect == "llama-cpp-python":
            return {"response_format": {"type": "json_object", "schema": _without_integer_bounds(schema)}}
        if self.dialect == "llamacpp":
            return {"response_format": {"type": "json_schema", "json_schema": {"schema": schema}}}
        return {"response_format": {"type": "json_schema", "json_schema": {"name": req.task, "strict": True,
                                                                            "schema": schema}}}

    def _is_legacy_vllm(self) -> bool:
        """vLLM took `structured_outputs` in 0.10.2 and dropped `guided_regex` in 0.12: ask
        the server's /version once (an unknown version gets the current field)."""
        if self._vllm_legacy is None:
            legacy = False
            try:
                resp = self._http.request("GET", f"{self.base_url}/version", headers=self._headers())
                if resp.status == 200:
                    numbers = [int(x) for x in re.findall(r"\d+", str(json.loads(resp.data).get("version", "")))[:3]]
                    legacy = bool(numbers) and tuple(numbers + [0, 0])[:3] < (0, 10, 2)
            except (TransportError, ValueError, AttributeError):
                pass
            self._vllm_legacy = legacy
        return self._vllm_legacy

    def _endpoint_and_body(self, req: VLMRequest) -> tuple[str, bytes]:
        """The URL and the JSON body. The images' base64 goes in after encoding the rest:
        it needs no JSON escaping, and scanning it cost json.dumps 0.25 ms a panel."""
        url, payload = self._endpoint_and_payload(req, [f"{self._image_token}{i}@" for i in range(len(req.images))])
        pieces = self._image_slot.split(json.dumps(payload))  # text, image index, text, ...
        body = [p.encode() if k % 2 == 0 else image_b64(req.images[int(p)]) for k, p in enumerate(pieces)]
        return url, b"".join(body)

    def _endpoint_and_payload(self, req: VLMRequest, images: list[str]) -> tuple[str, dict[str, Any]]:
        budget = self._budget(req.schema)
        if self.dialect == "ollama":  # Ollama takes a JSON schema and nothing finer
            messages = [{"role": role, "content": text, **({"images": images} if with_images else {})}
                        for role, text, with_images in turns(req)]
            return f"{self.base_url}/api/chat", {
                "model": self.model, "stream": False, **({"format": req.schema} if req.schema is not None else {}),
                "messages": messages, "options": {"temperature": self.temperature, "num_predict": budget},
            }
        pictures = [{"type": "image_url", "image_url": {"url": f"data:{req.mime};base64,{b64}"}} for b64 in images]
        messages = [{"role": role, "content": [{"type": "text", "text": text}] + pictures} if with_images else
                    {"role": role, "content": text} for role, text, with_images in turns(req)]
        return f"{self.base_url}/v1/chat/completions", {
            "model": self.model, "temperature": self.temperature, "max_tokens": budget,
            "messages": messages, **self._constraint(req),
        }

    def _parse(self, body: dict[str, Any]) -> tuple[str, dict[str, int], str | None]:
        if self.dialect == "ollama":
            text = body["message"]["content"]
            usage = {"prompt_tokens": int(body.get("prompt_eval_count", 0)), "completion_tokens": int(body.get("eval_count", 0))}
            finish = body.get("done_reason")
        else:
            choice = body["choices"][0]
            text = choice["message"]["content"]
            u = body.get("usage") or {}
            usage = {"prompt_tokens": int(u.get("prompt_tokens", 0)), "completion_tokens": int(u.get("completion_tokens", 0))}
            finish = choice.get("finish_reason")
        if not isinstance(text, str):
            raise TypeError("message content is not text")
        return text, usage, finish if isinstance(finish, str) else None

    # --- the call with retries ------------------------------------------------------------
    def complete(self, request: VLMRequest) -> Completion:
        if self._setup_failure is not None:
            failed = self._setup_failure
            raise VLMError(failed.kind, str(failed), 0)
        url, body = self._endpoint_and_body(request)
        start = time.perf_counter()
        last_kind, last_msg = "connection", ""
        for attempt in range(1, self.max_retries + 2):
            self._limiter.wait()
            wait: float | None = None
            try:
                resp = self._http.request("POST", url, body=body, headers=self._headers())
                status = resp.status
                if status == 429:
                    last_kind, last_msg = "http_429", f"rate limited (HTTP 429{self._server_message(resp.data)})"
                    wait = retry_after_seconds(resp.headers.get("Retry-After"))
                elif status >= 500:
                    last_kind, last_msg = "http_5xx", f"server error (HTTP {status}{self._server_message(resp.data)})"
                elif status >= 400:
                    refused = self._refused(status, resp.data, url, attempt)
                    if refused.kind in SETUP_KINDS:
                        self._setup_failure = refused
                    raise refused
                else:
                    try:
                        text, usage, finish = self._parse(json.loads(resp.data))
                    except (ValueError, KeyError, IndexError, TypeError) as exc:
                        last_kind, last_msg = "bad_response", f"unusable response body ({type(exc).__name__})"
                    else:
                        self._count_refusal(False)
                        return Completion(text=text, usage=usage, latency_s=time.perf_counter() - start, attempts=attempt,
                                          finish_reason=finish)
            except ConnectionRefused:
                last_kind, last_msg = "connection_refused", "connection refused (no server listening)"
            except TransportTimeout:
                last_kind, last_msg = "timeout", f"no answer within {self.timeout[1]:g} s"
            except TransportError as exc:  # reset, truncated body
                last_kind, last_msg = "connection", f"connection failed ({type(exc).__name__})"
            if attempt > self.max_retries:
                break
            if wait is None:  # exponential backoff with full jitter
                wait = random.uniform(0, min(self.backoff_max, self.backoff_base * 2 ** (attempt - 1)))
            log.debug("retrying after %s (attempt %d, waiting %.2f s)", last_kind, attempt, wait)
            time.sleep(min(wait, self.backoff_max))
        self._count_refusal(last_kind == "connection_refused")
        raise VLMError(last_kind, f"{last_msg}; gave up after {self.max_retries + 1} attempts", self.max_retries + 1)


def basic_credentials(url: str) -> str | None:
    """base64 of the URL's user:password (HTTP Basic), or None when the URL has none."""
    parts = urlsplit(url)
    if parts.username is None:
        return None
    pair = f"{unquote(parts.username)}:{unquote(parts.password or '')}"
    return base64.b64encode(pair.encode()).decode("ascii")


def server_message(body: bytes, secrets: Iterable[str] = ()) -> str:
    """': <the server's own error message>' from an error body, or '' when it gave none,
    with `secrets` (and URL credentials) masked before it is cut to length, so that no
    piece of a secret is left at the cut."""
    try:
        obj = json.loads(body)
        error = obj.get("error", obj) if isinstance(obj, dict) else obj
        message = error.get("message") or error.get("detail") if isinstance(error, dict) else error
    except (ValueError, AttributeError):
        message = body[:4096].decode("utf-8", "replace")
    text = " ".join(redact(str(message or ""), secrets).split())[:200]
    return f": {text}" if text else ""


def _without_integer_bounds(schema: Any) -> Any:
    if isinstance(schema, dict):
        out = {k: _without_integer_bounds(v) for k, v in schema.items()}
        if out.get("type") == "integer":
            out.pop("minimum", None)
            out.pop("maximum", None)
        return out
    if isinstance(schema, list):
        return [_without_integer_bounds(v) for v in schema]
    return schema
