"""``triscan-bench sites``: the bytes each regional fusion service receives, with and without region keys.

Three (``--regions``) Zenoh routers on 127.0.0.1, meshed (each connects to the others), stand for a
site's base stations; each router's own session subscribes as its region's service does. A
synthetic fleet (:mod:`triscan.tools.bench_fusion`: robots on a floor with boxes, each sweeping its
laser line over what is in front of it, 640 points per Profile) publishes one sweep per robot from
client sessions spread over the routers, the way agents publish (RELIABLE, BLOCK):

- **region keys** (this code): each Profile's key names the regions within the site's margin of
  its evidence (:class:`~triscan.agent.routing.RegionRouter`), and each service subscribes to
  ``robot/*/profile/**/<region>/**`` — the routers forward a Profile only to those regions;
- **baseline, no region keys** (one service's keys): every service subscribes to
  ``robot/*/profile`` and receives every Profile, to keep the ones of its region itself.

Printed per service: Profiles and payload bytes received (MB), and the ratio to the baseline in the
same run; also how many Profiles went to more than one region, and that each service got exactly
the Profiles its region needs. ``--json`` prints ``{"regions", "robots", "profiles",
"bytes_by_region_mb", "baseline_bytes_by_region_mb", "ratio_by_region", "mean_ratio",
"multi_region_fraction"}``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from triscan.protocol import Profile, encode, keys
from triscan.protocol.cli import examples
from triscan.protocol.site import Site, tiles_along_x

FLEET = "bench"


def synthetic_site_fleet(robots: int, field_m: float, seed: int = 5) -> list[Profile]:
    """One sweep of ``robots`` robots at random poses on a ``field_m`` square field of boxes, in order."""
    from triscan.tools.bench_fusion import ScanSettings, arena_scene, fleet_robots, sweep

    rng = np.random.default_rng(seed)
    scene = arena_scene()
    out: list[Profile] = []
    for k, robot in enumerate(fleet_robots(robots, rng, extent_m=field_m / 2 - 0.2)):
        out += sweep(scene, replace(robot, boot_id=k + 1), rng, ScanSettings()).profiles
    return out


def region_site(regions: int, field_m: float, margin_m: float) -> Site:
    """``regions`` tiles side by side along x over the field (names ``r0``, ``r1``, ...)."""
    half = field_m / 2
    edges = [-half - 1.0, *(-half + field_m * (i + 1) / regions for i in range(regions - 1)), half + 1.0]
    return tiles_along_x([f"r{i}" for i in range(regions)], edges, -half - 1.0, half + 1.0, margin_m)


def received(profiles: Sequence[Profile], site: Site, routed: bool, settle_s: float = 20.0) -> dict[str, list[int]]:
    """Publish ``profiles`` into a mesh of one router per region; ``region -> [messages, payload bytes]`` each got."""
    from triscan.agent.routing import RegionRouter
    from triscan.protocol.session import (
        client_config,
        data_publisher,
        local_endpoint,
        open_session,
        router_config,
        wait_for_subscribers,
    )

    names = site.names
    eps = [local_endpoint() for _ in names]
    counts = {n: [0, 0] for n in names}
    lock = threading.Lock()
    routers: list[Any] = []
    clients: list[Any] = []
    subs: list[Any] = []
    pubs: dict[str, Any] = {}
    try:
        for ep in eps:
            routers.append(open_session(replace(router_config([ep]), connect=tuple(e for e in eps if e != ep))))
        deadline = time.monotonic() + 10.0
        while any(len(list(r.info.routers_zid())) < len(eps) - 1 for r in routers) and time.monotonic() < deadline:
            time.sleep(0.05)

        for name, router in zip(names, routers, strict=True):
            def count(sample: Any, name: str = name) -> None:
                n = len(sample.payload.to_bytes())
                with lock:
                    counts[name][0] += 1
                    counts[name][1] += n

            key = keys.region_subscription(FLEET, "profile", name) if routed else keys.all_robots_key(FLEET, "profile")
            subs.append(router.declare_subscriber(key, count))
        clients = [open_session(client_config([ep])) for ep in eps]
        robots = sorted({p.robot_id for p in profiles})
        by_robot = {rid: clients[i % len(clients)] for i, rid in enumerate(robots)}
        routers_of = {rid: RegionRouter(FLEET, rid, site if routed else None) for rid in robots}
        expected = sum(len(routers_of[p.robot_id].regions_of_profile(p)) if routed else len(names) for p in profiles)
        for p in profiles:
            key = routers_of[p.robot_id].profile_key(p)
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = data_publisher(by_robot[p.robot_id], key)
                wait_for_subscribers(pub, 5.0)
            pub.put(encode(p))
        deadline = time.monotonic() + settle_s
        while sum(c[0] for c in counts.values()) < expected and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # nothing more comes (a Profile routed where it is not needed would show here)
    finally:
        for pub in pubs.values():
            pub.undeclare()
        for s in subs:
            s.undeclare()
        for c in clients:
            c.close()
        for r in routers:
            r.close()
    return counts


def main(argv: list[str] | None = None) -> int:
    from triscan.agent.routing import RegionRouter

    p = argparse.ArgumentParser(prog="triscan-bench sites", description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, default=12, help="robots in the field (default 12)")
    p.add_argument("--regions", type=int, default=3, help="regions (tiles along x), one router each (default 3)")
    p.add_argument("--field-m", type=float, default=3.0, help="side of the square field, m (default 3)")
    p.add_argument("--margin-m", type=float, default=0.3, help="the site's margin, m (default 0.3)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    examples(p, "triscan-bench sites", "triscan-bench sites --robots 24 --regions 4 --json")
    args = p.parse_args(argv)
    site = region_site(args.regions, args.field_m, args.margin_m)
    profiles = synthetic_site_fleet(args.robots, args.field_m)
    routed = received(profiles, site, routed=True)
    baseline = received(profiles, site, routed=False)
    need = {n: 0 for n in site.names}
    multi = 0
    for prof in profiles:
        regions = RegionRouter(FLEET, prof.robot_id, site).regions_of_profile(prof)
        multi += len(regions) > 1
        for r in regions:
            need[r] += 1
    mb = {n: routed[n][1] / 1e6 for n in site.names}
    base_mb = {n: baseline[n][1] / 1e6 for n in site.names}
    ratio = {n: mb[n] / base_mb[n] if base_mb[n] else math.nan for n in site.names}
    exact = all(routed[n][0] == need[n] for n in site.names) and all(baseline[n][0] == len(profiles)
                                                                      for n in site.names)
    result = {"regions": args.regions, "robots": args.robots, "profiles": len(profiles),
              "margin_m": args.margin_m, "field_m": args.field_m,
              "bytes_by_region_mb": {n: round(v, 3) for n, v in mb.items()},
              "baseline_bytes_by_region_mb": {n: round(v, 3) for n, v in base_mb.items()},
              "ratio_by_region": {n: round(v, 3) for n, v in ratio.items()},
              "mean_ratio": round(float(np.mean(list(ratio.values()))), 3),
              "multi_region_fraction": round(multi / max(1, len(profiles)), 3),
              "each_got_what_its_region_needs": exact}
    if args.json:
        print(json.dumps(result))
        return 0 if exact else 1
    print(f"{args.robots} robots, {len(profiles)} Profiles ({sum(len(q.points) for q in profiles):,} points) over "
          f"{args.regions} regions of a {args.field_m:g} m field, margin {args.margin_m:g} m; "
          f"{100 * result['multi_region_fraction']:.0f} % of the Profiles concern more than one region")
    print(f"{'service':<8} {'Profiles':>9} {'MB':>8}   {'baseline Profiles':>17} {'MB':>8}   ratio")
    for n in site.names:
        print(f"{n:<8} {routed[n][0]:>9} {mb[n]:>8.2f}   {baseline[n][0]:>17} {base_mb[n]:>8.2f}   x{ratio[n]:.2f}")
    print(f"mean ratio x{result['mean_ratio']:.2f} of the bytes without region keys (every service gets every "
          f"Profile); each service got exactly the Profiles its region needs: {'yes' if exact else 'NO'}")
    return 0 if exact else 1


if __name__ == "__main__":
    sys.exit(main())
