"""A small GEM host (secsgem, HSMS active) to drive and watch chipcell's SECS/GEM equipment.

Start a station with the interface on (``chipcell demo --secs``, or ``[secs] enabled = true``
in station.toml), then::

    python -m benchmarks.secs_host                       # connect, online, status, watch 30 s
    python -m benchmarks.secs_host --command PAUSE --command RESUME
    python -m benchmarks.secs_host --command PP-SELECT:demo-24 --watch 0
    python -m benchmarks.secs_host --programs            # S7F19 list
    python -m benchmarks.secs_host --upload demo-12 job.toml   # S7F3, checked by the station
    python -m benchmarks.secs_host --rtt 500 --watch 0   # S1F3 / S2F41 round trips, ms

It establishes communication (S1F13/F14), goes online (S1F17), links reports to every
collection event of the station (S2F33/F35/F37), prints the status variables (S1F3), sends
the remote commands in order (S2F41; ``NAME:PPID`` passes a PPID) with their HCACK, then
prints each S6F11 (event name and values) and S5F1 (alarm set / cleared) for ``--watch`` s.
Exit code 0, or 1 when the equipment does not answer.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import secsgem.common
import secsgem.gem
import secsgem.hsms

from controller.line.secs import stop_secsgem_threads, tcp_nodelay
from controller.line.secs_model import CE, DV, SV

_DV_NAMES = {v: k.lower() for k, v in vars(DV).items() if isinstance(v, int)}
_SV_NAMES = {v: k.lower() for k, v in vars(SV).items() if isinstance(v, int)}
_CE_NAMES = {ce.ceid: ce.name for ce in CE.ALL} | {
    1: "EquipmentOffline", 2: "ControlStateLocal", 3: "ControlStateRemote"}
_HCACK = {0: "done", 1: "invalid command", 2: "cannot perform now", 3: "parameter invalid",
          4: "will finish later", 5: "already in that condition", 6: "no such object"}


def _value(item: Any) -> Any:
    return item.get() if hasattr(item, "get") else item


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.secs_host",
                                description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1", help="equipment address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=5000, help="HSMS port (default 5000)")
    p.add_argument("--device-id", type=int, default=0, help="HSMS session id (default 0)")
    p.add_argument("--command", action="append", default=[],
                   help="remote command to send, e.g. STOP or PP-SELECT:demo-24 (repeatable)")
    p.add_argument("--programs", action="store_true", help="list the process programs (S7F19)")
    p.add_argument("--upload", nargs=2, metavar=("PPID", "FILE"),
                   help="send FILE as process program PPID (S7F3)")
    p.add_argument("--rtt", type=int, default=0, metavar="N",
                   help="measure N S1F3 and N S2F41 (unknown RCMD) round trips: median, p95 (ms)")
    p.add_argument("--watch", type=float, default=30.0,
                   help="seconds to print events and alarms (default 30; 0 = do not wait)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    settings = secsgem.hsms.HsmsSettings(
        address=args.host, port=args.port, connect_mode=secsgem.hsms.HsmsConnectMode.ACTIVE,
        device_type=secsgem.common.DeviceType.HOST, session_id=args.device_id)
    host = secsgem.gem.GemHostHandler(settings)
    host.events.collection_event_received += _print_event
    host.events.alarm_received += _print_alarm
    host.protocol.events.connected += lambda _data: tcp_nodelay(host)  # no Nagle delays
    host.enable()
    try:
        if not host.waitfor_communicating(20):
            print(f"no HSMS equipment answering on {args.host}:{args.port}", file=sys.stderr)
            return 1
        ident = host.settings.streams_functions.decode(host.are_you_there()).get()
        print(f"communicating with {ident[0]} {ident[1]}; online: ONLACK {host.go_online()}")
        for ce in CE.ALL:
            host.subscribe_collection_event(ce.ceid, list(ce.dvs))
        host.subscribe_collection_event(3, [1002])  # ControlStateRemote with ControlState
        svids = sorted(_SV_NAMES)
        values = host.settings.streams_functions.decode(host.send_and_waitfor_response(
            host.stream_function(1, 3)(svids))).get()
        print("status: " + ", ".join(f"{_SV_NAMES[s]}={v}" for s, v in zip(svids, values,
                                                                           strict=True)))
        if args.programs:
            programs = host.get_process_program_list()
            print("process programs: " + (", ".join(map(str, programs)) or "(none)"))
        if args.upload:
            ppid, path = args.upload
            ackc7 = host.send_process_program(ppid, Path(path).read_text(encoding="utf-8"))
            print(f"S7F3 {ppid}: ACKC7 {ackc7}" + (" (accepted)" if ackc7 == 0 else
                                                    " (refused: see the terminal message)"))
        for command in args.command:
            name, _, ppid = command.partition(":")
            params = [("PPID", ppid)] if ppid else []
            reply = host.send_remote_command(name, params)
            code = int(_value(reply.HCACK))
            print(f"S2F41 {command}: HCACK {code} ({_HCACK.get(code, '?')})")
        if args.rtt > 0:
            _round_trips(host, args.rtt)
        if args.watch > 0:
            print(f"watching for {args.watch:g} s ...")
            time.sleep(args.watch)
        return 0
    finally:
        stop_secsgem_threads(host)


def _round_trips(host: secsgem.gem.GemHostHandler, n: int) -> None:
    times = []
    request = host.stream_function(1, 3)([SV.PACKML_STATE])
    for _ in range(n):
        t0 = time.perf_counter()
        host.send_and_waitfor_response(request)
        times.append((time.perf_counter() - t0) * 1000.0)
    times.sort()
    print(f"S1F3 round trip over {n}: median {statistics.median(times):.2f} ms, "
          f"p95 {times[int(0.95 * (n - 1))]:.2f} ms")
    times = []
    for _ in range(n):  # an RCMD the equipment does not know: HCACK 1, nothing moves
        t0 = time.perf_counter()
        host.send_remote_command("NO-SUCH-COMMAND", [])
        times.append((time.perf_counter() - t0) * 1000.0)
    times.sort()
    print(f"S2F41 (unknown RCMD, HCACK 1) round trip over {n}: median "
          f"{statistics.median(times):.2f} ms, p95 {times[int(0.95 * (n - 1))]:.2f} ms")


def _print_event(data: dict[str, Any]) -> None:
    ceid = int(_value(data["ceid"]))
    values = ", ".join(f"{_DV_NAMES.get(v['dvid'], v['dvid'])}={v['value']}"
                       for v in data["values"])
    print(f"S6F11 {_CE_NAMES.get(ceid, ceid)}: {values}", flush=True)


def _print_alarm(data: dict[str, Any]) -> None:
    code = _value(data["code"])
    code = code[0] if isinstance(code, bytes | list) else int(code)
    state = "SET" if code & 0x80 else "cleared"
    print(f"S5F1 alarm {_value(data['alid'])} {state} (category {code & 0x7F}): "
          f"{_value(data['text'])}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
