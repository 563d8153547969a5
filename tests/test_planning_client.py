"""The VLM client and planner against a real HTTP server on loopback (127.0.0.1, ephemeral port)
serving canned chat-completions replies: success, timeout, 500 then success, non-retryable
errors, malformed bodies, and the retry-once-with-validation-message path. Nothing leaves the
machine: every URL below is 127.0.0.1."""

from __future__ import annotations

import base64
import dataclasses
import http.server
import json
import socket
import threading
import time

import numpy as np
import pytest

from smdjax.planning import (
    ChatClient,
    PlanningError,
    PlanParseError,
    VLMConfigError,
    VLMConnectionError,
    VLMHTTPError,
    VLMPlanner,
    VLMResponseError,
    VLMTimeoutError,
    build_annotated_keypoints,
    make_planner,
    resolve_vlm_config,
)
from smdjax.planning.client import build_messages, image_data_url

LOOPBACK = "127.0.0.1"
MODEL = "test-vlm"
API_KEY = "sk-test-not-a-secret"
CLIENT_TIMEOUT_S = 0.3
SERVER_DELAY_S = 1.5  # longer than CLIENT_TIMEOUT_S: the client must give up first
TIMEOUT_SLACK_S = 0.9  # a timed-out call must return well before the server would have answered
FAST_BACKOFF_S = 0.01
NUM_RIGID = 3
NUM_DEFORMABLE = 4
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TINY_PNG = PNG_MAGIC + b"not-really-an-image"


@dataclasses.dataclass
class Canned:
    """One canned response: HTTP status, body (dict -> JSON), and a delay before answering [s]."""

    status: int = 200
    body: object = None
    delay_s: float = 0.0


def completion(text: str) -> dict:
    return {
        "id": "x",
        "object": "chat.completion",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": text}}],
    }


class CannedServer:
    """Threaded HTTP server on 127.0.0.1:0 replaying ``Canned`` responses in order."""

    def __init__(self):
        self.responses: list[Canned] = []
        self.requests: list[dict] = []
        self.stop = threading.Event()
        owner = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                length = int(self.headers.get("Content-Length", 0))
                owner.requests.append(
                    {
                        "path": self.path,
                        "headers": dict(self.headers),
                        "json": json.loads(self.rfile.read(length)),
                    }
                )
                canned = owner.responses.pop(0) if owner.responses else Canned(500, {"error": "no canned reply"})
                if canned.delay_s and owner.stop.wait(canned.delay_s):
                    return
                payload = canned.body if isinstance(canned.body, (bytes, str)) else json.dumps(canned.body)
                payload = payload.encode() if isinstance(payload, str) else payload
                try:
                    self.send_response(canned.status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client timed out and left

        self.server = http.server.ThreadingHTTPServer((LOOPBACK, 0), Handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
        self.thread.start()

    @property
    def base_url(self) -> str:
        return f"http://{LOOPBACK}:{self.server.server_address[1]}/v1"

    def close(self):
        self.stop.set()
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def server():
    canned = CannedServer()
    yield canned
    canned.close()


def client_for(server: CannedServer, **overrides) -> ChatClient:
    config = {
        "base_url": server.base_url,
        "model": MODEL,
        "api_key": API_KEY,
        "timeout_s": CLIENT_TIMEOUT_S,
        "max_retries": 1,
        "backoff_s": FAST_BACKOFF_S,
    }
    config.update(overrides)
    return ChatClient(resolve_vlm_config(config, environ={}))


def keypoints():
    rng = np.random.default_rng(0)
    return build_annotated_keypoints(
        rng.normal(size=(NUM_RIGID, 3)),
        rng.normal(size=(NUM_DEFORMABLE, 3)),
        sparse_pairs_local=[(0, 1), (2, 3)],
    )


def plan_reply(deformable_id: int, rigid_id: int = 0) -> str:
    stages = [
        {
            "name": "lift",
            "type": "auxiliary",
            "robot": "A",
            "operation": "grasp_lift",
            "keypoint": NUM_RIGID + 1,
            "params": {"height_m": 0.05},
        },
        {"name": "grasp", "type": "auxiliary", "robot": "B", "operation": "grasp", "keypoint": rigid_id},
        {"name": "insert", "type": "interaction", "robot": "B", "pairs": [[rigid_id, deformable_id]]},
    ]
    return "```json\n" + json.dumps({"inferred_task": "insert", "stages": stages}) + "\n```"


MESSAGES = [{"role": "user", "content": "hello"}]


# --------------------------------------------------------------------------------------------
# Client
# --------------------------------------------------------------------------------------------
def test_client_sends_an_openai_compatible_request(server):
    server.responses.append(Canned(200, completion("hi there")))
    messages = build_messages("plan this", [TINY_PNG])
    assert client_for(server).complete(messages) == "hi there"
    (request,) = server.requests
    assert request["path"] == "/v1/chat/completions"
    assert request["headers"]["Authorization"] == f"Bearer {API_KEY}"
    body = request["json"]
    assert body["model"] == MODEL and body["messages"][0]["role"] == "system"
    text_part, image_part = body["messages"][1]["content"]
    assert text_part == {"type": "text", "text": "plan this"}
    url = image_part["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    assert base64.b64decode(url.split(",", 1)[1]) == TINY_PNG


def test_client_retries_after_a_500(server):
    server.responses += [Canned(500, {"error": "overloaded"}), Canned(200, completion("second time lucky"))]
    assert client_for(server, max_retries=1).complete(MESSAGES) == "second time lucky"
    assert len(server.requests) == 2


def test_client_gives_up_after_bounded_retries(server):
    server.responses += [Canned(503, {"error": "down"}) for _ in range(3)]
    with pytest.raises(VLMHTTPError, match="HTTP 503.*gave up after 3 attempts") as info:
        client_for(server, max_retries=2).complete(MESSAGES)
    assert info.value.status == 503 and "down" in info.value.body
    assert len(server.requests) == 3


def test_client_does_not_retry_a_client_error(server):
    server.responses += [Canned(401, {"error": "bad key"}), Canned(200, completion("never sent"))]
    with pytest.raises(VLMHTTPError, match="HTTP 401.*bad key") as info:
        client_for(server, max_retries=3).complete(MESSAGES)
    assert info.value.status == 401 and len(server.requests) == 1


def test_client_times_out(server):
    server.responses.append(Canned(200, completion("too late"), delay_s=SERVER_DELAY_S))
    start = time.monotonic()
    with pytest.raises(VLMTimeoutError, match=f"did not answer within {CLIENT_TIMEOUT_S} s"):
        client_for(server, max_retries=0).complete(MESSAGES)
    assert time.monotonic() - start < TIMEOUT_SLACK_S


def test_client_retries_after_a_timeout(server):
    server.responses += [
        Canned(200, completion("too late"), delay_s=SERVER_DELAY_S),
        Canned(200, completion("on time")),
    ]
    assert client_for(server, max_retries=1).complete(MESSAGES) == "on time"
    assert len(server.requests) == 2


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        ("<html>gateway</html>", "not JSON"),
        ({"choices": []}, "no choices"),
        (completion("   "), "empty reply"),
    ],
)
def test_client_rejects_malformed_bodies(server, body, expected):
    server.responses.append(Canned(200, body))
    with pytest.raises(VLMResponseError, match=expected):
        client_for(server).complete(MESSAGES)


def test_client_reports_an_unreachable_endpoint():
    with socket.socket() as probe:  # a loopback port that nothing listens on
        probe.bind((LOOPBACK, 0))
        port = probe.getsockname()[1]
    config = {
        "base_url": f"http://{LOOPBACK}:{port}/v1",
        "model": MODEL,
        "max_retries": 1,
        "backoff_s": FAST_BACKOFF_S,
    }
    with pytest.raises(VLMConnectionError, match="cannot reach VLM endpoint.*gave up after 2 attempts"):
        ChatClient(resolve_vlm_config(config, environ={})).complete(MESSAGES)


def test_config_comes_from_the_environment():
    environ = {
        "SMDJAX_VLM_BASE_URL": f"http://{LOOPBACK}:1/v1/",
        "SMDJAX_VLM_MODEL": "env-model",
        "SMDJAX_VLM_API_KEY": API_KEY,
    }
    config = resolve_vlm_config({}, environ=environ)
    assert (config.model, config.api_key) == ("env-model", API_KEY)
    assert config.completions_url == f"http://{LOOPBACK}:1/v1/chat/completions"
    assert API_KEY not in repr(config)
    assert resolve_vlm_config({"model": "override"}, environ=environ).model == "override"


@pytest.mark.parametrize(
    ("config", "expected"),
    [
        ({}, "SMDJAX_VLM_BASE_URL"),
        ({"base_url": "ftp://host/v1", "model": MODEL}, "http\\(s\\) URL"),
        ({"base_url": f"http://{LOOPBACK}:1/v1"}, "SMDJAX_VLM_MODEL"),
        ({"base_url": f"http://{LOOPBACK}:1/v1", "model": MODEL, "timeout_s": 0}, "timeout_s > 0"),
        ({"base_url": f"http://{LOOPBACK}:1/v1", "model": MODEL, "retries": 3}, "unknown VLM config key"),
    ],
)
def test_config_errors_name_the_problem(config, expected):
    with pytest.raises(VLMConfigError, match=expected):
        resolve_vlm_config(config, environ={})


def test_image_data_url_rejects_unknown_formats():
    assert image_data_url(b"\xff\xd8\xff\xe0jpeg").startswith("data:image/jpeg;base64,")
    with pytest.raises(ValueError, match="PNG or JPEG"):
        image_data_url(b"GIF89a")


# --------------------------------------------------------------------------------------------
# Planner: one retry with the validation message
# --------------------------------------------------------------------------------------------
def test_planner_accepts_a_good_first_reply(server):
    server.responses.append(Canned(200, completion(plan_reply(NUM_RIGID + 1))))
    result = VLMPlanner(client_for(server)).plan("insert it", keypoints(), images=[TINY_PNG, TINY_PNG])
    assert result.planner_name == f"vlm:{MODEL}" and result.attempts == 1
    assert result.stages[-1].pairs == ((0, NUM_RIGID + 1),)
    assert "```json" in result.raw_reply
    prompt = server.requests[0]["json"]["messages"][1]["content"][0]["text"]
    assert "Image 2: frames of ONE successful demonstration" in prompt


def test_planner_retries_once_with_the_validation_message(server):
    hallucinated = plan_reply(deformable_id=99)
    server.responses += [
        Canned(200, completion(hallucinated)),
        Canned(200, completion(plan_reply(NUM_RIGID + 2))),
    ]
    result = VLMPlanner(client_for(server)).plan("insert it", keypoints(), images=[TINY_PNG])
    assert result.attempts == 2 and result.stages[-1].pairs == ((0, NUM_RIGID + 2),)
    retry_messages = server.requests[1]["json"]["messages"]
    assert retry_messages[-2] == {"role": "assistant", "content": hallucinated}
    assert retry_messages[-1]["role"] == "user"
    assert "keypoint(s) [99] not among the annotated keypoints" in retry_messages[-1]["content"]


def test_planner_gives_up_after_the_single_retry(server):
    server.responses += [
        Canned(200, completion("no idea")),
        Canned(200, completion(plan_reply(deformable_id=1))),  # rigid-rigid pair
        Canned(200, completion(plan_reply(NUM_RIGID + 1))),  # must never be requested
    ]
    with pytest.raises(PlanParseError, match="no valid plan in 2 attempts") as info:
        VLMPlanner(client_for(server)).plan("insert it", keypoints(), images=[TINY_PNG])
    message = str(info.value)
    assert "not JSON" in message and "both keypoints lie on the rigid object" in message
    assert len(server.requests) == 2


def test_planner_needs_the_annotated_image(server):
    with pytest.raises(PlanningError, match="needs images"):
        VLMPlanner(client_for(server)).plan("insert it", keypoints(), images=[])
    assert not server.requests


def test_make_planner_talks_to_the_configured_endpoint(server):
    server.responses.append(Canned(200, completion(plan_reply(NUM_RIGID + 1))))
    environ = {"SMDJAX_VLM_BASE_URL": server.base_url, "SMDJAX_VLM_MODEL": MODEL}
    planner = make_planner({"task": "racket", "vlm": {"timeout_s": CLIENT_TIMEOUT_S}}, environ=environ)
    result = planner.plan("insert the racket", keypoints(), images=[TINY_PNG])
    assert result.planner_name == f"vlm:{MODEL}" and len(server.requests) == 1
    assert "Authorization" not in server.requests[0]["headers"]  # no key configured


# --------------------------------------------------------------------------------------------
# Deadlines: whole replies, not reads
# --------------------------------------------------------------------------------------------
class RawServer:
    """A loopback TCP server that answers each connection with ``serve(connection)``."""

    def __init__(self, serve):
        self.sock = socket.socket()
        self.sock.bind((LOOPBACK, 0))
        self.sock.listen(8)
        self.stop = threading.Event()
        self.connections = 0

        def loop():
            while not self.stop.is_set():
                try:
                    conn, _ = self.sock.accept()
                except OSError:
                    return
                self.connections += 1
                threading.Thread(target=self._serve, args=(serve, conn), daemon=True).start()

        threading.Thread(target=loop, daemon=True).start()

    def _serve(self, serve, conn):
        with conn:
            try:
                conn.recv(65536)
                serve(conn, self.stop)
            except OSError:
                pass  # the client gave up and closed

    @property
    def base_url(self) -> str:
        return f"http://{LOOPBACK}:{self.sock.getsockname()[1]}/v1"

    def close(self):
        self.stop.set()
        self.sock.close()


def trickle(every_s: float, whole_reply: bool = False):
    """Send one byte every ``every_s`` seconds: a whole chat reply, or an endless body."""
    if whole_reply:
        body = json.dumps(completion("slow but complete")).encode()
        data = f"HTTP/1.1 200 OK\r\nContent-Length: {len(body)}\r\n\r\n".encode() + body
    else:
        data = b"HTTP/1.1 200 OK\r\nContent-Length: 100000\r\n\r\n" + b" " * 100000

    def serve(conn, stop):
        for byte in data:
            if stop.wait(every_s):
                return
            conn.sendall(bytes([byte]))

    return serve


def silent(conn, stop):
    stop.wait(30.0)


def test_a_server_that_trickles_bytes_cannot_hold_the_client_past_its_deadline():
    server = RawServer(trickle(0.05))  # one byte every 50 ms: every single read is quick
    try:
        config = {"base_url": server.base_url, "model": MODEL, "timeout_s": 0.6, "max_retries": 0}
        start = time.monotonic()
        with pytest.raises(VLMTimeoutError, match="did not answer within 0.6 s"):
            ChatClient(resolve_vlm_config(config, environ={})).complete(MESSAGES)
        assert 0.55 < time.monotonic() - start < 0.6 + TIMEOUT_SLACK_S
    finally:
        server.close()


def test_a_slow_reply_that_ends_in_time_is_read_whole():
    server = RawServer(trickle(0.0005, whole_reply=True))  # the whole reply, slowly
    try:
        config = {"base_url": server.base_url, "model": MODEL, "timeout_s": 20.0, "max_retries": 0}
        assert ChatClient(resolve_vlm_config(config, environ={})).complete(MESSAGES) == "slow but complete"
    finally:
        server.close()


def test_a_silent_server_costs_one_deadline_not_one_per_retry():
    server = RawServer(silent)
    try:
        config = {
            "base_url": server.base_url,
            "model": MODEL,
            "timeout_s": 0.5,
            "deadline_s": 0.8,
            "max_retries": 2,
            "backoff_s": FAST_BACKOFF_S,
        }
        start = time.monotonic()
        with pytest.raises(VLMTimeoutError, match=r"gave up after 2 attempts within the 0.8 s deadline"):
            ChatClient(resolve_vlm_config(config, environ={})).complete(MESSAGES)
        assert 0.75 < time.monotonic() - start < 0.8 + TIMEOUT_SLACK_S
        assert server.connections == 2  # 0.5 s, then the 0.3 s left; no third attempt
    finally:
        server.close()
