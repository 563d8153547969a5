"""OpenAI-compatible chat-completions client (standard library only) and the VLM planner.

Configuration (a mapping, each key falling back to an environment variable):

=============  ========================  ===================================================
key            environment variable      meaning
=============  ========================  ===================================================
base_url       ``SMDJAX_VLM_BASE_URL``   e.g. ``https://api.openai.com/v1`` (``/chat/completions``
                                         is appended)
model          ``SMDJAX_VLM_MODEL``      model name sent in the request, e.g. ``gpt-4o``
api_key        ``SMDJAX_VLM_API_KEY``    sent as ``Authorization: Bearer <key>`` (optional for
                                         local servers)
timeout_s      -                         deadline of one attempt [s]: connecting, sending and the
                                         WHOLE reply (not per read; default 60)
deadline_s     -                         deadline of one request with all its retries and backoff
                                         [s] (default 120)
max_retries    -                         extra attempts on timeouts, connection errors, HTTP 429
                                         and 5xx, while the deadline allows (default 2)
backoff_s      -                         first retry delay [s], doubled each retry (default 1)
temperature    -                         sampling temperature (default 0)
max_tokens     -                         reply length limit (default 2048)
=============  ========================  ===================================================

Images are sent inline as base64 ``data:`` URLs in ``image_url`` content parts. Errors are
specific: :class:`VLMConfigError`, :class:`VLMTimeoutError`, :class:`VLMConnectionError`,
:class:`VLMHTTPError` (with ``status``), :class:`VLMResponseError`; all derive from
:class:`VLMError`.

:class:`VLMPlanner` sends the prompt and images, parses the reply, and when the parser rejects
it, asks ONCE more with the rejection message appended to the conversation.
"""

from __future__ import annotations

import base64
import dataclasses
import http.client
import ipaddress
import json
import os
import socket
import ssl
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Mapping, Sequence
from pathlib import Path

from .keypoints import AnnotatedKeypoints
from .parser import PlanParseError, parse_plan
from .prompt import build_prompt, build_retry_message
from .stages import PlanningError, PlanResult

ENV_BASE_URL = "SMDJAX_VLM_BASE_URL"
ENV_MODEL = "SMDJAX_VLM_MODEL"
ENV_API_KEY = "SMDJAX_VLM_API_KEY"

DEFAULT_TIMEOUT_S = 60.0
DEFAULT_DEADLINE_S = 120.0
_READ_CHUNK_BYTES = 65536
DEFAULT_MAX_RETRIES = 2
DEFAULT_BACKOFF_S = 1.0
DEFAULT_TEMPERATURE = 0.0
DEFAULT_MAX_TOKENS = 2048
RETRYABLE_STATUS = frozenset({408, 429, 500, 502, 503, 504})
_MAX_BODY_CHARS_IN_ERROR = 300
_CONFIG_KEYS = {
    "base_url",
    "model",
    "api_key",
    "timeout_s",
    "deadline_s",
    "max_retries",
    "backoff_s",
    "temperature",
    "max_tokens",
}

SYSTEM_MESSAGE = (
    "You are a careful robot task planner. You answer with one JSON object that follows the "
    "template you are given, and you only use keypoint ids that are annotated in the image."
)


class VLMError(PlanningError, RuntimeError):
    """Any failure talking to the vision-language model endpoint."""


class VLMConfigError(VLMError):
    """The endpoint is not configured correctly (missing model, bad URL, bad option)."""


class VLMTimeoutError(VLMError):
    """The endpoint did not send its whole reply within ``timeout_s`` (or the request's retries
    ran past ``deadline_s``)."""


class VLMConnectionError(VLMError):
    """The endpoint could not be reached (refused, DNS failure, reset) after all retries."""


class VLMHTTPError(VLMError):
    """The endpoint answered with an HTTP error status (``status``; ``body`` is an excerpt)."""

    def __init__(self, message: str, status: int, body: str = ""):
        super().__init__(message)
        self.status = status
        self.body = body


class VLMResponseError(VLMError):
    """The endpoint answered 200 but not with a chat-completions reply holding text."""


@dataclasses.dataclass(frozen=True)
class VLMConfig:
    """Resolved endpoint settings (see the module docstring); the key is hidden from ``repr``."""

    base_url: str
    model: str
    api_key: str | None = dataclasses.field(default=None, repr=False)
    timeout_s: float = DEFAULT_TIMEOUT_S
    deadline_s: float = DEFAULT_DEADLINE_S
    max_retries: int = DEFAULT_MAX_RETRIES
    backoff_s: float = DEFAULT_BACKOFF_S
    temperature: float = DEFAULT_TEMPERATURE
    max_tokens: int = DEFAULT_MAX_TOKENS

    @property
    def completions_url(self) -> str:
        return self.base_url.rstrip("/") + "/chat/completions"


def endpoint_configured(config: Mapping | None = None, environ: Mapping[str, str] | None = None) -> bool:
    """Whether a base URL is given in ``config`` or the environment (then the VLM planner is used)."""
    environ = os.environ if environ is None else environ
    return bool((config or {}).get("base_url") or environ.get(ENV_BASE_URL))


def resolve_vlm_config(config: Mapping | None = None, environ: Mapping[str, str] | None = None) -> VLMConfig:
    """Settings from ``config`` with environment fallbacks for base_url / model / api_key.

    Raises:
      VLMConfigError: unknown keys, no base URL or model, a URL that is not http(s), bad numbers.
    """
    environ = os.environ if environ is None else environ
    config = dict(config or {})
    unknown = sorted(set(config) - _CONFIG_KEYS)
    if unknown:
        raise VLMConfigError(f"unknown VLM config key(s) {unknown}; known keys: {sorted(_CONFIG_KEYS)}")
    base_url = config.get("base_url") or environ.get(ENV_BASE_URL)
    model = config.get("model") or environ.get(ENV_MODEL)
    api_key = config.get("api_key") or environ.get(ENV_API_KEY) or None
    if not base_url:
        raise VLMConfigError(f"no VLM endpoint: set config 'base_url' or the environment variable {ENV_BASE_URL}")
    parsed = urllib.parse.urlparse(str(base_url))
    if parsed.scheme not in ("http", "https") or not parsed.netloc:
        raise VLMConfigError(f"VLM base_url must be an http(s) URL like https://host/v1, got {base_url!r}")
    if not model:
        raise VLMConfigError(f"VLM endpoint {base_url!r} is configured but no model: set config 'model' or {ENV_MODEL}")
    try:
        settings = VLMConfig(
            base_url=str(base_url),
            model=str(model),
            api_key=api_key,
            timeout_s=float(config.get("timeout_s", DEFAULT_TIMEOUT_S)),
            deadline_s=float(config.get("deadline_s", DEFAULT_DEADLINE_S)),
            max_retries=int(config.get("max_retries", DEFAULT_MAX_RETRIES)),
            backoff_s=float(config.get("backoff_s", DEFAULT_BACKOFF_S)),
            temperature=float(config.get("temperature", DEFAULT_TEMPERATURE)),
            max_tokens=int(config.get("max_tokens", DEFAULT_MAX_TOKENS)),
        )
    except (TypeError, ValueError) as error:
        raise VLMConfigError(f"bad VLM config value: {error}") from None
    if settings.timeout_s <= 0 or settings.deadline_s <= 0 or settings.max_retries < 0 or settings.backoff_s < 0:
        raise VLMConfigError("VLM config needs timeout_s > 0, deadline_s > 0, max_retries >= 0 and backoff_s >= 0")
    return settings


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------
def image_data_url(image: bytes | str | Path) -> str:
    """``data:image/png;base64,...`` URL of PNG/JPEG bytes or of an image file path."""
    data = Path(image).read_bytes() if isinstance(image, (str, Path)) else bytes(image)
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        mime = "image/png"
    elif data.startswith(b"\xff\xd8"):
        mime = "image/jpeg"
    else:
        raise ValueError("images must be PNG or JPEG bytes (or a path to such a file)")
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


def build_messages(prompt_text: str, images: Sequence[bytes | str | Path] = ()) -> list[dict]:
    """Chat messages: a system message, then one user message with the prompt and the images."""
    content = [{"type": "text", "text": prompt_text}]
    content += [{"type": "image_url", "image_url": {"url": image_data_url(image)}} for image in images]
    return [{"role": "system", "content": SYSTEM_MESSAGE}, {"role": "user", "content": content}]


def _reply_text(payload) -> str:
    try:
        content = payload["choices"][0]["message"]["content"]
    except (KeyError, IndexError, TypeError):
        raise VLMResponseError(
            "the endpoint's reply has no choices[0].message.content: " + json.dumps(payload)[:_MAX_BODY_CHARS_IN_ERROR]
        ) from None
    if isinstance(content, list):  # some servers return content parts
        content = "".join(part.get("text", "") for part in content if isinstance(part, dict))
    if not isinstance(content, str) or not content.strip():
        raise VLMResponseError("the endpoint returned an empty reply")
    return content


def _is_loopback(url: str) -> bool:
    host = urllib.parse.urlparse(url).hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# --------------------------------------------------------------------------------------------
# Client
# --------------------------------------------------------------------------------------------
def _proxy_for(url: str) -> str | None:
    """The environment's proxy for ``url`` (``https_proxy`` / ``http_proxy``, honouring
    ``no_proxy``); loopback endpoints (local servers, tests) never go through a proxy."""
    parts = urllib.parse.urlsplit(url)
    if _is_loopback(url) or urllib.request.proxy_bypass(parts.hostname or ""):
        return None
    return urllib.request.getproxies().get(parts.scheme)


def _open_connection(url: str, timeout_s: float) -> tuple[http.client.HTTPConnection, str]:
    """An unconnected HTTP(S) connection for ``url`` (through the environment's proxy, if any)
    and the request target to send."""
    parts = urllib.parse.urlsplit(url)
    secure = parts.scheme == "https"
    target = parts.path + (f"?{parts.query}" if parts.query else "")
    port = parts.port or (443 if secure else 80)
    proxy = _proxy_for(url)
    if proxy is None:
        if secure:
            return http.client.HTTPSConnection(
                parts.hostname, port, timeout=timeout_s, context=ssl.create_default_context()
            ), target
        return http.client.HTTPConnection(parts.hostname, port, timeout=timeout_s), target
    p = urllib.parse.urlsplit(proxy if "://" in proxy else f"http://{proxy}")
    if secure:  # a CONNECT tunnel through the proxy, TLS with the endpoint
        conn = http.client.HTTPSConnection(
            p.hostname, p.port or 80, timeout=timeout_s, context=ssl.create_default_context()
        )
        conn.set_tunnel(parts.hostname, port)
        return conn, target
    return http.client.HTTPConnection(p.hostname, p.port or 80, timeout=timeout_s), url


class _Watchdog:
    """Shuts a connection's socket down at a deadline, which ends any blocked connect, send or
    read at once (a server that trickles bytes cannot hold the client past the deadline)."""

    def __init__(self, conn: http.client.HTTPConnection, seconds: float):
        self.conn, self.fired = conn, False
        self.timer = threading.Timer(max(seconds, 0.0), self._fire)
        self.timer.daemon = True

    def _fire(self) -> None:
        self.fired = True
        sock = self.conn.sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def __enter__(self):
        self.timer.start()
        return self

    def __exit__(self, *exc) -> None:
        self.timer.cancel()
        self.conn.close()


class _HTTPStatusError(Exception):
    def __init__(self, status: int, reason: str, body: str):
        super().__init__(status, reason, body)
        self.status, self.reason, self.body = status, reason, body


@dataclasses.dataclass(frozen=True)
class ChatClient:
    """Minimal chat-completions client: a deadline per attempt and per request (not per read),
    bounded retries with exponential backoff."""

    config: VLMConfig

    def _post_once(self, body: bytes, seconds: float) -> bytes:
        """POST ``body``; the whole exchange must end within ``seconds`` (else ``TimeoutError``)."""
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self.config.api_key:
            headers["Authorization"] = f"Bearer {self.config.api_key}"
        conn, target = _open_connection(self.config.completions_url, seconds)
        deadline = time.monotonic() + seconds
        with _Watchdog(conn, seconds) as watchdog:
            try:
                conn.request("POST", target, body=body, headers=headers)
                response = conn.getresponse()
                chunks = []
                while chunk := response.read(_READ_CHUNK_BYTES):
                    chunks.append(chunk)
                    if time.monotonic() > deadline:
                        raise TimeoutError
            except (OSError, http.client.HTTPException):
                if watchdog.fired or time.monotonic() >= deadline:
                    raise TimeoutError from None
                raise
            if watchdog.fired:
                raise TimeoutError
        raw = b"".join(chunks)
        if response.status >= 400:
            text = raw.decode("utf-8", "replace")[:_MAX_BODY_CHARS_IN_ERROR]
            raise _HTTPStatusError(response.status, response.reason, text)
        return raw

    def complete(self, messages: Sequence[dict]) -> str:
        """Send ``messages``; return the reply text.

        Each attempt must end within ``timeout_s`` (its whole reply, however slowly the bytes
        come), the request with its retries within ``deadline_s``. Retries (``max_retries`` times,
        delay ``backoff_s * 2**k``, while the deadline allows) on timeouts, connection errors,
        HTTP 408/429/5xx; other HTTP errors fail at once.

        Raises:
          VLMTimeoutError, VLMConnectionError, VLMHTTPError, VLMResponseError.
        """
        body = json.dumps(
            {
                "model": self.config.model,
                "messages": list(messages),
                "temperature": self.config.temperature,
                "max_tokens": self.config.max_tokens,
            }
        ).encode("utf-8")
        url = self.config.completions_url
        attempts = self.config.max_retries + 1
        request_deadline = time.monotonic() + self.config.deadline_s
        last_error: VLMError | None = None
        made = 0
        for attempt in range(attempts):
            if attempt:
                delay = self.config.backoff_s * 2 ** (attempt - 1)
                if time.monotonic() + delay >= request_deadline:
                    break
                time.sleep(delay)
            seconds = min(self.config.timeout_s, request_deadline - time.monotonic())
            if seconds <= 0:
                break
            made += 1
            try:
                raw = self._post_once(body, seconds)
            except _HTTPStatusError as error:
                last_error = VLMHTTPError(
                    f"VLM endpoint {url} answered HTTP {error.status} {error.reason}: {error.body}",
                    error.status,
                    error.body,
                )
                if error.status not in RETRYABLE_STATUS:
                    raise last_error from None
                continue
            except TimeoutError:
                last_error = VLMTimeoutError(f"VLM endpoint {url} did not answer within {seconds:.3g} s")
                continue
            except (OSError, http.client.HTTPException) as error:
                reason = getattr(error, "strerror", None) or error
                last_error = VLMConnectionError(f"cannot reach VLM endpoint {url}: {reason}")
                continue
            try:
                payload = json.loads(raw.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError):
                raise VLMResponseError(
                    f"VLM endpoint {url} returned a body that is not JSON: {raw[:_MAX_BODY_CHARS_IN_ERROR]!r}"
                ) from None
            return _reply_text(payload)
        gave_up = f"{last_error} (gave up after {made} attempt{'s' if made > 1 else ''}"
        gave_up += f" within the {self.config.deadline_s:g} s deadline)" if made < attempts else ")"
        if isinstance(last_error, VLMHTTPError):
            raise VLMHTTPError(gave_up, last_error.status, last_error.body)
        raise type(last_error)(gave_up)


# --------------------------------------------------------------------------------------------
# Planner
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class VLMPlanner:
    """Plans by asking a vision-language model (prompt of :mod:`smdjax.planning.prompt`)."""

    client: ChatClient

    @classmethod
    def from_config(cls, config: Mapping | None = None, environ: Mapping[str, str] | None = None) -> VLMPlanner:
        return cls(ChatClient(resolve_vlm_config(config, environ)))

    @property
    def name(self) -> str:
        return f"vlm:{self.client.config.model}"

    def plan(
        self,
        task_description: str,
        keypoints: AnnotatedKeypoints,
        images: Sequence[bytes | str | Path] = (),
    ) -> PlanResult:
        """Ask for a plan; retry once with the parser's message if the first reply is rejected.

        Args:
          task_description: the task in words.
          keypoints: what the annotated image shows (ids the reply may use).
          images: the annotated keypoint image FIRST, then demonstration frames (PNG/JPEG bytes or paths).

        Raises:
          PlanParseError: both replies were rejected (the message holds both rejections).
          VLMError: the endpoint failed.
          PlanningError: no image was given.
        """
        if not images:
            raise PlanningError(
                "the VLM planner needs images: the annotated keypoint image first, then demonstration "
                "frames (see smdjax.planning.annotate.planner_images)"
            )
        prompt_text = build_prompt(task_description, keypoints, num_demonstration_images=max(len(images) - 1, 0))
        messages = build_messages(prompt_text, images)
        first_reply = self.client.complete(messages)
        try:
            return PlanResult(parse_plan(first_reply, keypoints), self.name, first_reply, attempts=1)
        except PlanParseError as first_error:
            retry_messages = messages + [
                {"role": "assistant", "content": first_reply},
                {"role": "user", "content": build_retry_message(str(first_error))},
            ]
            second_reply = self.client.complete(retry_messages)
            try:
                return PlanResult(parse_plan(second_reply, keypoints), self.name, second_reply, attempts=2)
            except PlanParseError as second_error:
                raise PlanParseError(
                    f"{self.name} gave no valid plan in 2 attempts.\nfirst reply: {first_error}\n"
                    f"second reply (after sending that message back): {second_error}",
                    second_error.problems,
                ) from None
