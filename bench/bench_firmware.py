"""Firmware numbers: flash and SRAM use, the encoder ISR's cost measured in simavr, and simavr's speed."""

from __future__ import annotations

import os
import re
import statistics
import subprocess
import time

from roverd import hil

F_CPU_HZ = 16_000_000
THESIS_ISR_BUDGET_US = 1390.0  # the thesis's per-edge budget (1.39 ms)


def _sizes() -> dict[str, int]:
    proc = subprocess.run(
        ["make", "-C", str(hil.FIRMWARE_DIR), "size"], capture_output=True, text=True, timeout=300, check=True
    )
    flash = re.search(r"flash: (\d+) bytes", proc.stdout)
    sram = re.search(r"sram: (\d+) bytes", proc.stdout)
    if not flash or not sram:
        raise RuntimeError(f"no sizes in make output:\n{proc.stdout}")
    return {"flash_bytes": int(flash.group(1)), "sram_static_bytes": int(sram.group(1))}


def _speed(left_eps: float, right_eps: float, wall_s: float) -> float:
    """Simulated seconds per wall second with the firmware running and the given encoder edge rates."""
    with hil.HilHarness(realtime=False) as h:
        fd = hil.open_pty_raw(h.pty_path)  # keep the pty drained so telemetry flows as on the rover
        try:
            h.set_edges(left_eps, right_eps)
            h.go()
            sim0, wall0 = h.speed()
            t_end = time.monotonic() + wall_s
            while time.monotonic() < t_end:
                try:
                    os.read(fd, 65536)
                except BlockingIOError:
                    time.sleep(0.005)
            sim1, wall1 = h.speed()
        finally:
            os.close(fd)
    return (sim1 - sim0) / (wall1 - wall0)


def _isr(edges: int) -> hil.IsrStats:
    with hil.HilHarness(realtime=False) as h:
        fd = hil.open_pty_raw(h.pty_path)
        try:
            h.go()
            h.set_edges(20_000, -20_000, edges)
            while h.edge_counts()[2]:
                try:
                    os.read(fd, 65536)
                except BlockingIOError:
                    time.sleep(0.005)
            return h.isr_stats()
        finally:
            os.close(fd)


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Flash/SRAM use, encoder ISR cycles and us (mean, max, latency), simavr speed idle and at 20k edges/s."""
    missing = hil.missing_tools()
    if missing:
        return {"skipped": f"missing tools: {', '.join(missing)}"}
    hil.build(("all", "hil"))
    out: dict[str, float | int | str] = dict(_sizes())
    stats = _isr(2000 if quick else 20_000)
    out["encoder_isr_calls"] = stats.calls
    out["encoder_isr_cycles_mean"] = round(stats.mean_cycles, 1)
    out["encoder_isr_cycles_max"] = stats.max_cycles
    out["encoder_isr_us_max"] = round(stats.max_cycles / (F_CPU_HZ / 1e6), 2)
    out["encoder_isr_latency_us_max"] = round(stats.max_latency_cycles / (F_CPU_HZ / 1e6), 2)
    out["encoder_isr_vs_thesis_budget"] = round(THESIS_ISR_BUDGET_US / (stats.max_cycles / 16.0), 1)
    wall_s = 1.0 if quick else 3.0
    repeats = 1 if quick else 3
    out["simavr_speed_idle_x"] = round(statistics.median(_speed(0, 0, wall_s) for _ in range(repeats)), 2)
    out["simavr_speed_20k_edges_x"] = round(
        statistics.median(_speed(20_000, 20_000, wall_s) for _ in range(repeats)), 2
    )
    return out


if __name__ == "__main__":
    for k, v in run(quick=True).items():
        print(f"{k}: {v}")
