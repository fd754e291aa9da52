"""`sean-together doctor`: a recording's health, from a linear read (works on damaged files too)."""

from __future__ import annotations

import json
import statistics
from dataclasses import dataclass, field
from pathlib import Path

from storage.layout import part_of
from storage.recovery import scan

NS = 1_000_000_000


@dataclass
class ChannelHealth:
    """One channel's messages; made at its first message, so its first and last times exist."""

    topic: str
    schema: str
    first: int
    last: int
    count: int = 0
    seqs: list[int] = field(default_factory=list)
    latencies: list[int] = field(default_factory=list)  # log_time - publish_time

    @property
    def rate_hz(self) -> float:
        if self.count < 2 or self.last == self.first:
            return 0.0
        return (self.count - 1) / ((self.last - self.first) / NS)

    def gaps(self) -> tuple[int, int]:
        """(number of gaps, frames missing) in the per-stream sequence numbers."""
        if not self.seqs:
            return 0, 0
        ordered = sorted(set(self.seqs))
        holes = [b - a - 1 for a, b in zip(ordered, ordered[1:]) if b - a > 1]
        return len(holes), sum(holes)


def diagnose(path: Path) -> dict:
    info, stream = scan(path)
    channels: dict[int, ChannelHealth] = {}
    clocks: dict[str, list[dict]] = {}
    pauses: list[dict] = []
    open_pause: dict | None = None
    for channel, message in stream:
        t = message.log_time
        health = channels.get(channel.id)
        if health is None:
            schema = info.schemas.get(channel.schema_id)
            health = channels[channel.id] = ChannelHealth(
                channel.topic, schema.name if schema else "", first=t, last=t
            )
        health.count += 1
        health.first = min(health.first, t)
        health.last = max(health.last, t)
        if channel.topic.startswith("/world/"):
            health.seqs.append(message.sequence)
            health.latencies.append(message.log_time - message.publish_time)
        elif channel.topic.startswith("/clock/"):
            clocks.setdefault(channel.topic.removeprefix("/clock/"), []).append(
                json.loads(message.data)
            )
        elif channel.topic == "/protocol/effects":
            effect = json.loads(message.data)
            if effect["kind"] == "pause":
                prompt = (effect.get("prompt") or {}).get("id")
                open_pause = {"start": effect["due"], "prompt": prompt}
            elif effect["kind"] in ("resume", "task_ended", "session_ended") and open_pause:
                pauses.append(
                    {
                        **open_pause,
                        "end": effect["due"],
                        "seconds": (effect["due"] - open_pause["start"]) / NS,
                    }
                )
                open_pause = None
    streams = []
    for health in sorted(channels.values(), key=lambda h: h.topic):
        n_gaps, missing = health.gaps()
        entry = {
            "topic": health.topic,
            "schema": health.schema,
            "count": health.count,
            "rate_hz": round(health.rate_hz, 2),
            "first": health.first,
            "last": health.last,
        }
        if health.seqs:
            entry.update(
                gaps=n_gaps,
                missing=missing,
                latency_ms_median=round(statistics.median(health.latencies) / 1e6, 3),
            )
        streams.append(entry)
    times = [h.first for h in channels.values()] + [h.last for h in channels.values()]
    offsets = {}
    for client, reports in clocks.items():
        values = [r["offset"] for r in reports]
        offsets[client] = {
            "estimates": len(reports),
            "first_ms": values[0] / 1e6,
            "last_ms": values[-1] / 1e6,
            "rtt_ms_median": statistics.median(r["rtt"] for r in reports) / 1e6,
            "drift_ppm_last": reports[-1].get("drift_ppm", 0.0),
        }
    metadata = {m.name: dict(m.metadata) for m in info.metadata}
    session = metadata.get("session", {})
    # The file's name says whose recording it is, and which part, if its metadata is lost.
    named, part = part_of(path) or (None, None)
    return {
        "path": str(path),
        "complete": info.complete,
        "damage": info.damage,
        "problems": info.problems,
        "session_id": session.get("session_id") or named,
        "part": part,
        "mode": session.get("mode"),
        "time_scale": session.get("time_scale"),
        "messages": info.messages,
        "start": min(times) if times else None,
        "end": max(times) if times else None,
        "streams": streams,
        "clock_offsets": offsets,
        "pauses": pauses,
    }


def format_report(report: dict) -> str:
    lines = [
        f"{report['path']}: {'complete' if report['complete'] else 'DAMAGED'}"
        + (f" ({report['damage']})" if report["damage"] else "")
    ]
    for problem in report["problems"][1:]:  # the first one is the damage, above
        lines.append(f"also: {problem}")
    if report["session_id"]:
        part = f", part {report['part']}" if report["part"] else ""
        lines.append(
            f"session {report['session_id']}{part} ({report['mode']}, clock x"
            f"{report['time_scale']}), {report['messages']} messages"
        )
    if report["start"] is not None:
        lines.append(
            f"time range: {(report['end'] - report['start']) / NS:.3f} s "
            f"({report['start']} .. {report['end']} ns)"
        )
    lines.append(
        f"{'topic':<26} {'schema':<32} {'count':>8} {'rate Hz':>9} {'gaps':>5} "
        f"{'missing':>8} {'latency ms':>10}"
    )
    for s in report["streams"]:
        lines.append(
            f"{s['topic']:<26} {s['schema']:<32} {s['count']:>8} {s['rate_hz']:>9.2f} "
            f"{s.get('gaps', ''):>5} {s.get('missing', ''):>8} "
            f"{s.get('latency_ms_median', ''):>10}"
        )
    for client, c in report["clock_offsets"].items():
        lines.append(
            f"clock {client}: {c['estimates']} estimates, offset {c['first_ms']:.3f} -> "
            f"{c['last_ms']:.3f} ms, rtt median {c['rtt_ms_median']:.3f} ms, drift "
            f"{c['drift_ppm_last']:.2f} ppm"
        )
    pauses = report["pauses"]
    if pauses:
        total = sum(p["seconds"] for p in pauses)
        lines.append(
            f"pauses: {len(pauses)}, {total:.1f} s in all, longest "
            f"{max(p['seconds'] for p in pauses):.1f} s"
        )
    return "\n".join(lines)
