"""Cached, validated, concurrent calls to a backend: what the query and refine stages use."""
from __future__ import annotations

import json
import time
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

from physlabel.vlm.base import Completion, VLMBackend, VLMError, VLMRequest
from physlabel.vlm.cache import CallCache, cache_key


_POOL_LOCK = threading.Lock()


@dataclass
class CallResult:
    text: str | None  # None when the call failed
    cached: bool
    usage: dict[str, int] = field(default_factory=dict)
    latency_s: float = 0.0
    attempts: int = 0
    mock: bool = False
    error_kind: str | None = None
    error: str | None = None
    finish_reason: str | None = None  # "length": the answer was cut off by the token budget

    @property
    def truncated(self) -> bool:
        return self.finish_reason == "length"


class VLMClient:
    """One backend + the workspace cache + a bounded pool shared by all objects in flight."""

    def __init__(self, backend: VLMBackend, cache: CallCache | None, *, prompt_version: str,
                 answer_retries: int = 1, identity: dict | None = None):
        self.backend = backend
        # The model identity the stage records (base.backend_identity): the same key in the
        # cache, so another model saved into the same folder never reuses these answers.
        self.identity = identity or {"backend": backend.name, "model": backend.model, "params": backend.params()}
        self._identity_key = json.dumps(self.identity, sort_keys=True, default=str)  # once, not per call
        self.cache = cache
        self.prompt_version = prompt_version
        self.answer_retries = answer_retries
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        self._inflight: dict[str, Future] = {}  # key -> the first caller's result

    def key(self, request: VLMRequest) -> str:
        params: dict = {}
        extras = getattr(self.backend, "cache_extras", None)
        if extras is not None:  # inputs beyond image and prompt that determine this backend's answer
            params = {"extras": extras(request)}
        return cache_key(images=request.images, prompt=request.prompt, prompt_version=self.prompt_version,
                         backend=self.backend.name, model=self._identity_key,
                         params=params, messages=request.messages)

    def ask(self, request: VLMRequest, is_valid: Callable[[str], bool] = lambda _: True) -> CallResult:
        """One call, from the cache when it was made before; an identical call already in
        flight is waited for, not repeated. An invalid answer is asked again up to
        `answer_retries` times, and the last answer is what gets cached and judged."""
        key = self.key(request)
        hit = self.cache.get(key) if self.cache is not None else None
        if hit is not None:
            return CallResult(text=hit["text"], cached=True, usage=hit.get("usage", {}),
                              latency_s=0.0, attempts=0, mock=hit.get("mock", False),
                              finish_reason=hit.get("finish_reason"))
        with self._lock:
            leader = self._inflight.get(key)
            if leader is None:
                self._inflight[key] = mine = Future()
        if leader is not None:
            first = leader.result()
            return CallResult(text=first.text, cached=first.text is not None, usage={}, attempts=0, mock=first.mock,
                              error_kind=first.error_kind, error=first.error, finish_reason=first.finish_reason)
        try:
            result = self._call(key, request, is_valid)
            mine.set_result(result)
            return result
        except BaseException as exc:
            mine.set_exception(exc)
            raise
        finally:
            with self._lock:
                del self._inflight[key]

    def _call(self, key: str, request: VLMRequest, is_valid: Callable[[str], bool]) -> CallResult:
        start = time.perf_counter()
        attempts = 0
        usage: dict[str, int] = {}
        completion: Completion | None = None
        try:
            for _ in range(1 + self.answer_retries):
                completion = self.backend.complete(request)
                attempts += completion.attempts
                for k, v in completion.usage.items():
                    usage[k] = usage.get(k, 0) + int(v)
                if is_valid(completion.text):
                    break
        except VLMError as exc:
            return CallResult(text=None, cached=False, latency_s=time.perf_counter() - start,
                              attempts=attempts + exc.attempts, error_kind=exc.kind, error=str(exc))
        assert completion is not None
        result = CallResult(text=completion.text, cached=False, usage=usage, latency_s=time.perf_counter() - start,
                            attempts=attempts, mock=completion.mock, finish_reason=completion.finish_reason)
        if self.cache is not None:
            self.cache.put(key, {"text": completion.text, "usage": usage, "mock": completion.mock,
                                 "finish_reason": completion.finish_reason})
        return result

    def submit(self, request: VLMRequest, is_valid: Callable[[str], bool] = lambda _: True) -> Future:
        """Queue one call on the shared pool (at most `backend.concurrency` in flight), so a
        caller can keep composing the next request while this one is on the wire."""
        if self.backend.concurrency <= 1:
            future: Future = Future()
            future.set_result(self.ask(request, is_valid))
            return future
        if self._pool is None:
            with _POOL_LOCK:
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(max_workers=self.backend.concurrency, thread_name_prefix="vlm")
        return self._pool.submit(self.ask, request, is_valid)

    def __getstate__(self):  # process pools rebuild the thread pool and lock on their side
        state = dict(self.__dict__)
        state.update(_pool=None, _lock=None, _inflight={})
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()
