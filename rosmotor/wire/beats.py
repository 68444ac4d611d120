"""
What each launcher of a graph split across hosts says of itself (``/rosmotor/launch``).

One JSON text per std_msgs/msg/String: ``host``, ``pid``, ``nodes`` (those it
runs), ``state`` (``running``, or how its part ended) with ``why``, and the last
complete ``tick`` it heard. The recorder keeps the hosts and their nodes in the
bag's run description; :mod:`rosmotor.graph.hosts` acts on the rest.
"""
import json
import os
import socket
from typing import Dict, List, Optional


def host_name() -> str:
    """
    This host's name, as the bag records it.
    """
    return socket.gethostname()


def beat(host: str, nodes: List[str], state: str = 'running', why: str = '',
         tick: int = -1) -> str:
    """
    One launcher's report, as the text of a std_msgs/msg/String.
    """
    return json.dumps({'host': host, 'pid': os.getpid(), 'nodes': list(nodes),
                       'state': state, 'why': why, 'tick': tick}, sort_keys=True)


def read_beat(text: str) -> Optional[dict]:
    """
    A launcher's report, or None for text that is none.
    """
    try:
        d = json.loads(text)
    except ValueError:
        return None
    if not isinstance(d, dict) or not isinstance(d.get('nodes'), list) \
            or not isinstance(d.get('host'), str):
        return None
    return d


def merge_hosts(hosts: Dict[str, List[str]], host: str, nodes: List[str],
                order: List[str]) -> bool:
    """
    Add ``nodes`` to ``hosts[host]`` (kept in ``order``); True if anything changed.
    """
    had = set(hosts.get(host, ()))
    now = had | set(nodes)
    if now == had:
        return False
    hosts[host] = [n for n in order if n in now] + sorted(now - set(order))
    return True
