"""`annotate_many` with the openai backend against a real local OpenAI-compatible server."""

import base64
import logging
import sqlite3
import time

import pytest
from vlm_fixtures import Reply, make_request, segment_count, valid_answer

from lerobot_emma.annotate import AnnotationStats, AnnotatorConfig, annotate_many
from lerobot_emma.annotate.runner import RateLimiter

KEY = "sk-test-0123456789-secret"


def config(vlm, **overrides):
    fields = {"backend": "openai", "base_url": f"{vlm.root}/v1", "progress": False, "backoff_s": 0.01}
    return AnnotatorConfig(**{**fields, **overrides})


def run(vlm, requests, **overrides):
    return list(annotate_many(requests, config(vlm, **overrides)))


def test_valid_fenced_answer_and_the_request_sent(vlm, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    [result] = run(vlm, [make_request("ep|0", segments=3)], frames_per_segment=2)
    assert result.ok and not result.cached
    assert result.subtasks == ("subtask 1", "subtask 2", "subtask 3")
    assert result.reasons == ("reason 1", "reason 2", "reason 3")
    [seen] = vlm.seen
    assert seen.path == "/v1/chat/completions"
    assert seen.headers["authorization"] == f"Bearer {KEY}"
    body = seen.body
    assert body["model"] == "Qwen/Qwen2.5-VL-7B-Instruct"
    assert (body["temperature"], body["top_p"], body["max_tokens"]) == (1.5, 0.99, 4096)
    assert "top_k" not in body
    [message] = body["messages"]
    kinds = [part["type"] for part in message["content"]]
    assert kinds == ["text"] + ["text", "image_url", "image_url"] * 3
    assert [p["text"] for p in message["content"][1::3]] == ["Segment 1:", "Segment 2:", "Segment 3:"]
    url = message["content"][2]["image_url"]["url"]
    assert url.startswith("data:image/jpeg;base64,")
    assert base64.b64decode(url.split(",", 1)[1])[:2] == b"\xff\xd8"  # JPEG magic


def test_no_key_sends_no_authorization(vlm, monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    assert run(vlm, [make_request("e")])[0].ok
    assert "authorization" not in vlm.seen[0].headers


def test_invalid_answers_are_retried_with_the_validation_error(vlm):
    vlm.script.extend([Reply("I see a robot."), Reply("{1: [reach, carrot]}"), Reply(valid_answer(3))])
    [result] = run(vlm, [make_request("e", segments=3)])
    assert result.ok and vlm.hits == 3
    second, third = vlm.seen[1].body["messages"], vlm.seen[2].body["messages"]
    assert [m["role"] for m in second] == ["user", "assistant", "user"]
    assert second[1]["content"] == "I see a robot."
    assert "no dict" in second[2]["content"]
    assert [m["role"] for m in third] == ["user", "assistant", "user", "assistant", "user"]
    assert "no valid dict" in third[4]["content"]


def test_wrong_segment_number_then_valid(vlm):
    vlm.script.extend([Reply(valid_answer(2)), Reply(valid_answer(3, fenced=False))])
    [result] = run(vlm, [make_request("e", segments=3)])
    assert result.ok and vlm.hits == 2
    feedback = vlm.seen[1].body["messages"][-1]["content"]
    assert "wrong segment number" in feedback and "exactly 3 entries" in feedback


def test_the_episode_fails_after_max_attempts_with_the_last_outcome(vlm):
    vlm.default = lambda body: Reply(valid_answer(segment_count(body) + 1))
    vlm.script.append(Reply(""))
    [result] = run(vlm, [make_request("e", segments=2)], max_attempts=3)
    assert (result.subtasks, result.error, vlm.hits) == (None, "wrong segment number", 3)


def test_empty_or_malformed_response_body_is_no_response(vlm):
    vlm.script.extend([Reply(None), Reply("   ")])
    [result] = run(vlm, [make_request("e")], max_attempts=2)
    assert (result.error, vlm.hits) == ("no response", 2)


def test_slow_response_times_out_and_is_retried(vlm):
    vlm.script.append(Reply(valid_answer(3), delay=1.0))
    [result] = run(vlm, [make_request("e")], timeout_s=0.5)
    assert result.ok and vlm.hits == 2


def test_always_slow_fails_with_a_timeout(vlm):
    vlm.default = lambda body: Reply(valid_answer(3), delay=1.0)
    [result] = run(vlm, [make_request("e")], timeout_s=0.5, max_retries=1)
    assert result.error == "timeout after 0.5 s" and vlm.hits == 2


def test_429_honours_retry_after(vlm):
    vlm.script.append(Reply(status=429, headers={"Retry-After": "0.3"}))
    [result] = run(vlm, [make_request("e")])
    assert result.ok and vlm.hits == 2
    assert vlm.seen[1].time - vlm.seen[0].time >= 0.3


def test_429_without_retry_after_backs_off_exponentially(vlm):
    vlm.script.extend([Reply(status=429), Reply(status=503), Reply(status=502)])
    started = time.monotonic()
    [result] = run(vlm, [make_request("e")], backoff_s=0.05)
    assert result.ok and vlm.hits == 4
    gaps = [b.time - a.time for a, b in zip(vlm.seen, vlm.seen[1:], strict=False)]
    assert gaps[0] >= 0.025 and gaps[1] >= 0.05 and gaps[2] >= 0.1  # 0.05 * 2**k, jitter in [0.5, 1]
    assert time.monotonic() - started < 2


def test_500_fails_after_max_retries_and_400_is_not_retried(vlm):
    vlm.default = lambda body: Reply(status=500, body="internal error")
    [result] = run(vlm, [make_request("e")], max_retries=2)
    assert result.error == "http 500: internal error" and vlm.hits == 3
    vlm.default = lambda body: Reply(status=400, body="bad model")
    [result] = run(vlm, [make_request("e")])
    assert result.error == "http 400: bad model" and vlm.hits == 4


def test_results_keep_input_order_under_concurrency(vlm):
    delays = {f"ep|{i}": 0.02 * ((7 * i) % 5) for i in range(12)}

    def reply(body):
        key = next(k for k in delays if f"'task {k}'" in body["messages"][0]["content"][0]["text"])
        return Reply(valid_answer(segment_count(body)), delay=delays[key])

    vlm.default = reply
    requests = [
        make_request(key, segments=1 + i % 3, instruction=f"task {key}") for i, key in enumerate(delays)
    ]
    results = run(vlm, requests, concurrency=4)
    assert [r.key for r in results] == list(delays)
    assert all(len(r.subtasks) == q.num_segments for r, q in zip(results, requests, strict=True))
    assert 2 <= vlm.max_in_flight <= 4


def test_input_is_consumed_lazily(vlm):
    pulled = []

    def requests():
        for i in range(20):
            pulled.append(i)
            yield make_request(f"ep|{i}")

    stream = annotate_many(requests(), config(vlm, concurrency=2))
    first = next(stream)
    assert first.key == "ep|0" and len(pulled) <= 4  # at most 2 x concurrency pending
    assert len([first, *stream]) == 20


def test_cache_prevents_a_second_call_and_failures_are_not_cached(vlm, tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    cache = tmp_path / "cache" / "annotations.sqlite"
    vlm.default = lambda body: Reply(valid_answer(segment_count(body)))
    vlm.script.extend([Reply("no")] * 3)  # the first episode fails all three attempts
    requests = [make_request(f"ep|{i}") for i in range(3)]
    first = run(vlm, requests, cache_path=cache, concurrency=1)
    assert [r.ok for r in first] == [False, True, True] and vlm.hits == 5
    stats = AnnotationStats()
    second = list(annotate_many(requests, config(vlm, cache_path=cache), stats=stats))
    assert vlm.hits == 6  # only the failed episode is asked again
    assert [r.cached for r in second] == [False, True, True]
    assert [r.subtasks for r in second[1:]] == [r.subtasks for r in first[1:]]
    assert (stats.ok, stats.failed, stats.cached) == (3, 0, 2)
    with sqlite3.connect(cache) as db:
        assert db.execute("SELECT COUNT(*) FROM answers").fetchone() == (3,)
    other_model = run(vlm, requests[1:2], cache_path=cache, model="other")
    assert not other_model[0].cached and vlm.hits == 7


def test_api_key_never_leaks(vlm, tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("MY_VLM_KEY", KEY)
    caplog.set_level(logging.DEBUG)
    cache = tmp_path / "cache.sqlite"
    echo = Reply(status=401, body=f"invalid key {KEY}")
    vlm.script.extend([echo, Reply(status=500, body=f"upstream saw Bearer {KEY}")])
    results = run(
        vlm,
        [make_request("a"), make_request("b"), make_request("c")],
        cache_path=cache,
        api_key_env="MY_VLM_KEY",
        max_retries=0,
        concurrency=1,
    )
    assert vlm.seen[0].headers["authorization"] == f"Bearer {KEY}"
    assert results[0].error == "http 401: invalid key <redacted>"
    assert results[1].error == "http 500: upstream saw Bearer <redacted>"
    assert results[2].ok
    assert KEY not in caplog.text and "annotation failed for a" in caplog.text
    assert all(KEY not in repr(r) for r in results)
    for path in tmp_path.iterdir():
        assert KEY.encode() not in path.read_bytes()


def test_progress_bar_shows_the_counts(vlm, capsys, tmp_path):
    vlm.script.extend([Reply(status=400)])
    requests = [make_request(f"ep|{i}") for i in range(3)]
    list(annotate_many(requests, config(vlm, progress=True, cache_path=tmp_path / "c.sqlite", concurrency=1)))
    assert "failed=1" in capsys.readouterr().err
    stats = AnnotationStats()
    list(annotate_many(requests, config(vlm, progress=True, cache_path=tmp_path / "c.sqlite"), stats=stats))
    err = capsys.readouterr().err
    assert "3/3" in err and "cached=2" in err and "ok=3" in err and "failed=0" in err
    assert (stats.ok, stats.failed, stats.cached) == (3, 0, 2)


def test_dry_run_prints_prompts_and_calls_nothing(vlm, capsys):
    results = run(vlm, [make_request("ep|0", segments=2), make_request("ep|1", segments=3)], dry_run=True)
    assert vlm.hits == 0
    assert [(r.subtasks, r.error) for r in results] == [(None, "dry run")] * 2
    out = capsys.readouterr().out
    assert "ep|0: 2 segments, 6 images" in out and "ep|1: 3 segments, 9 images" in out
    assert "The robot successfully completed a task" in out


def test_rate_limit_spaces_requests(vlm):
    started = time.monotonic()
    results = run(vlm, [make_request(f"ep|{i}") for i in range(3)], requests_per_minute=600)  # 1 per 0.1 s
    assert all(r.ok for r in results)
    assert time.monotonic() - started >= 0.2  # the third request may not start before 0.2 s


def test_rate_limiter_schedules_across_threads():
    sleeps = []
    limiter = RateLimiter(per_minute=60, sleep=sleeps.append)  # one per second
    for _ in range(3):
        limiter.wait()
    assert len(sleeps) == 2
    assert sleeps[0] == pytest.approx(1.0, abs=0.05) and sleeps[1] == pytest.approx(2.0, abs=0.05)


def test_a_bad_request_fails_alone(vlm):
    bad = make_request("bad")
    bad = type(bad)(bad.key, bad.instruction, bad.segment_ids[:-1], bad.frames, bad.states, bad.actions)
    results = run(vlm, [bad, make_request("good")])
    assert results[0].error.startswith("invalid request") and results[1].ok and vlm.hits == 1


def test_misconfiguration_raises_before_any_request(monkeypatch):
    with pytest.raises(ValueError, match="base_url"):
        list(annotate_many([make_request("e")], AnnotatorConfig(backend="openai")))
    monkeypatch.delenv("UNSET_KEY_VAR", raising=False)
    with pytest.raises(ValueError, match="UNSET_KEY_VAR"):
        list(
            annotate_many(
                [], AnnotatorConfig(backend="openai", base_url="http://x/v1", api_key_env="UNSET_KEY_VAR")
            )
        )
    with pytest.raises(ValueError, match="backend"):
        AnnotatorConfig(backend="claude")


def test_stopping_early_drops_queued_requests(vlm):
    vlm.default = lambda body: Reply(valid_answer(segment_count(body)), delay=0.05)
    stream = annotate_many((make_request(f"ep|{i}") for i in range(20)), config(vlm, concurrency=2))
    assert next(stream).key == "ep|0"
    stream.close()
    assert vlm.hits <= 4


def test_top_k_is_sent_when_set(vlm):
    run(vlm, [make_request("e")], top_k=20, model="local-model")
    assert (vlm.seen[0].body["top_k"], vlm.seen[0].body["model"]) == (20, "local-model")
