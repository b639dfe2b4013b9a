"""Issue 27 item 14: the Dask allow-list reads addresses as Dask does.

The allow-list (TETRAPIPE_DASK_ALLOW, tetrapipe.flows.build_config.check_dask_address) used
to parse with urllib's urlsplit, which reads some addresses differently from Dask's own
parser (distributed.comm.parse_address + parse_host_port): `tcp://evil@dask-scheduler:8786`
was checked as host dask-scheduler (Dask's host is `evil@dask-scheduler`), urlsplit drops
tabs and newlines that Dask keeps in the host, port 0 was checked as 8786, a leading space,
a trailing `/`, a query or a fragment were ignored, `TCP://` passed. Every such address is now
refused, an accepted address is read exactly as Dask reads it, and the address the build
connects to is the canonical form of the one checked.
"""
from __future__ import annotations

import pytest

from tetrapipe.flows.build_config import (
    BuildArgumentError,
    _dask_key,
    check_dask_address,
    dask_address_canonical,
)

ALLOW = "dask-scheduler:8786, 10.0.0.5:9000, [fd00::5]:8786"

#: addresses the urlsplit check accepted as an allow-listed scheduler, which Dask reads as
#: another host or port (or cannot connect to at all)
MISREAD = [
    "tcp://evil@dask-scheduler:8786",          # Dask's host: "evil@dask-scheduler"
    "tcp://:password@dask-scheduler:8786",
    "tcp://dask-scheduler:8786@10.0.0.5:9000",  # both sides allow-listed, Dask reads neither
    "tcp://dask-scheduler\t:8786",             # urlsplit drops the tab, Dask keeps it
    "tcp://dask-sch\neduler:8786",
    "tcp://dask-scheduler:8786\r",
    " tcp://dask-scheduler:8786",              # Dask's scheme: " tcp"
    "tcp://dask-scheduler:0",                  # checked as 8786, Dask connects to port 0
    "dask-scheduler:0",
    "tcp://dask-scheduler:8786/",              # Dask: int("8786/") fails
    "tcp://dask-scheduler:8786?x=1",
    "tcp://dask-scheduler:8786#frag",
    "tcp://dask-scheduler:08786",              # not canonical
    "TCP://dask-scheduler:8786",               # Dask has no backend "TCP"
]


@pytest.mark.parametrize("addr", MISREAD)
def test_misread_addresses_are_refused(addr, monkeypatch):
    monkeypatch.setenv("TETRAPIPE_DASK_ALLOW", ALLOW)
    for deployed in (True, False):
        with pytest.raises(BuildArgumentError, match="dask_address"):
            check_dask_address(addr, deployed=deployed)


def test_accepted_addresses_are_read_as_dask_reads_them(monkeypatch):
    """Every address the check accepts gives, through Dask's own parser, the (scheme,
    host, port) the check compared; the connected address is the canonical one."""
    from distributed.comm.addressing import parse_address, parse_host_port

    monkeypatch.setenv("TETRAPIPE_DASK_ALLOW", ALLOW)
    accepted = {"tcp://dask-scheduler:8786": "tcp://dask-scheduler:8786",
                "dask-scheduler:8786": "tcp://dask-scheduler:8786",
                "dask-scheduler": "tcp://dask-scheduler:8786",
                "tcp://DASK-Scheduler:8786": "tcp://dask-scheduler:8786",
                "tcp://10.0.0.5:9000": "tcp://10.0.0.5:9000",
                "tcp://[fd00::5]:8786": "tcp://[fd00::5]:8786"}
    for addr, canonical in accepted.items():
        check_dask_address(addr, deployed=True)
        assert dask_address_canonical(addr) == canonical
        scheme, loc = parse_address(canonical)
        host, port = parse_host_port(loc)              # no default: the port is explicit
        assert (scheme, host.lower(), port) == _dask_key(addr)
    for addr in MISREAD:
        assert _dask_key(addr) is None, addr
        with pytest.raises(BuildArgumentError):
            dask_address_canonical(addr)


def test_a_misread_allow_list_entry_is_an_error_of_the_list(monkeypatch):
    """An entry Dask would read differently is refused as the list's error (it used to be
    read as the host after the `@`)."""
    monkeypatch.setenv("TETRAPIPE_DASK_ALLOW", "evil@dask-scheduler:8786")
    with pytest.raises(BuildArgumentError, match="TETRAPIPE_DASK_ALLOW entry"):
        check_dask_address("tcp://dask-scheduler:8786", deployed=True)


def test_the_build_connects_to_the_checked_address(monkeypatch):
    """_task_runner hands DaskTaskRunner the canonical address (port filled in), not the
    parameter as typed."""
    import tetrapipe.flows.scheduling as scheduling

    seen = {}

    class FakeRunner:
        def __init__(self, **kw):
            seen.update(kw)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(scheduling, "DaskTaskRunner", FakeRunner)
    with scheduling._task_runner("dask", 1, "Dask-Scheduler", "pool"):
        pass
    assert seen == {"address": "tcp://dask-scheduler:8786"}
