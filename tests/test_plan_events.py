"""service.plan_events: listeners hear changes; a failing listener never reaches the writer."""

from __future__ import annotations

import logging
import threading

import pytest

from service import plan_events


def test_listeners_hear_building_ids_and_can_be_removed() -> None:
    heard: list[frozenset[str]] = []
    plan_events.add_listener(heard.append)
    plan_events.add_listener(heard.append)  # idempotent: heard once per notice
    try:
        plan_events.notify_plans_changed(["a", "b", "a"])
        plan_events.notify_plans_changed([])  # nothing changed: no call
    finally:
        plan_events.remove_listener(heard.append)
    plan_events.notify_plans_changed(["c"])
    plan_events.remove_listener(heard.append)  # already removed: ignored
    assert heard == [frozenset({"a", "b"})]


def test_failing_listener_is_logged_and_others_still_run(
    caplog: pytest.LogCaptureFixture,
) -> None:
    heard: list[frozenset[str]] = []

    def broken(ids: frozenset[str]) -> None:
        raise RuntimeError("listener bug")

    plan_events.add_listener(broken)
    plan_events.add_listener(heard.append)
    try:
        with caplog.at_level(logging.ERROR, logger="bldgctl.plan_events"):
            plan_events.notify_plans_changed(iter(["x"]))
    finally:
        plan_events.remove_listener(broken)
        plan_events.remove_listener(heard.append)
    assert heard == [frozenset({"x"})]
    assert any("listener" in r.getMessage() for r in caplog.records)


def test_concurrent_notifiers_and_registrations() -> None:
    count = [0]
    lock = threading.Lock()

    def listener(ids: frozenset[str]) -> None:
        with lock:
            count[0] += len(ids)

    plan_events.add_listener(listener)

    def churn() -> None:
        def other(ids: frozenset[str]) -> None:
            return None

        for _ in range(200):
            plan_events.add_listener(other)
            plan_events.remove_listener(other)

    def notify() -> None:
        for _ in range(200):
            plan_events.notify_plans_changed(["b1"])

    threads = [threading.Thread(target=f) for f in (churn, notify, notify)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        plan_events.remove_listener(listener)
    assert count[0] == 400
