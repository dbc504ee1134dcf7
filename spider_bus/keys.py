"""Key expressions of the telemetry bus: ``spider/<instance>/<source>/<topic>``."""
from __future__ import annotations

from spider_link.contract import LOOPBACK, instance_ports

KEY_ROOT = "spider"
SOURCES = ("sitl", "autopilot")
_FORBIDDEN = set("*$?#")              # zenoh wildcard / reserved characters


def default_endpoint(instance: int) -> str:
    """The loopback router endpoint the launcher embeds for instance ``i``."""
    if not isinstance(instance, int) or instance < 0:
        raise ValueError(f"instance must be an int >= 0, got {instance!r}")
    return f"tcp/{LOOPBACK}:{instance_ports(instance).zenoh}"


def check_topic(topic: str) -> str:
    """A topic is one or more '/'-separated non-empty chunks without wildcard characters."""
    if not isinstance(topic, str) or not topic:
        raise ValueError(f"topic must be a non-empty string, got {topic!r}")
    if any(not part for part in topic.split("/")) or _FORBIDDEN & set(topic):
        raise ValueError(f"bad topic {topic!r}: use '/'-separated names without * $ ? #")
    return topic


def make_key(instance: int, source: str, topic: str) -> str:
    if not isinstance(instance, int) or instance < 0:
        raise ValueError(f"instance must be an int >= 0, got {instance!r}")
    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    return f"{KEY_ROOT}/{instance}/{source}/{check_topic(topic)}"


def parse_key(key: str) -> tuple[int, str, str] | None:
    """``'spider/0/sitl/state'`` -> ``(0, 'sitl', 'state')``; None for a key outside the layout."""
    parts = str(key).split("/", 3)
    if len(parts) != 4 or parts[0] != KEY_ROOT or not parts[1].isdigit() or not parts[3]:
        return None
    return int(parts[1]), parts[2], parts[3]


def topic_of_key(key: str) -> str | None:
    """``'spider/0/sitl/state'`` -> ``'sitl/state'`` (the name the schemas are keyed by)."""
    parsed = parse_key(key)
    return None if parsed is None else f"{parsed[1]}/{parsed[2]}"
