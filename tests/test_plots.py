"""write_figures renders five PNGs headless from a synthetic record."""

from __future__ import annotations

import numpy as np

from mavquad.plots import write_figures
from mavquad.record import FlightRecord

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
NAMES = ["position.png", "orientation.png", "motor_forces.png", "motor_speeds.png", "wind.png"]


def synthetic_record(K=200, wind=True):
    t = np.linspace(0.0, 10.0, K)
    pos = np.column_stack([np.sin(t), np.cos(t), 1.0 - np.exp(-t)])
    ref = np.tile([0.0, 1.0, 1.0], (K, 1))
    ref[K // 2:, 0] = 1.0
    euler = 0.1 * np.column_stack([np.sin(t), np.cos(t), t / 10.0])
    F = 2.0 + 0.1 * np.column_stack([np.sin(t + i) for i in range(4)])
    W = np.column_stack([0.3 * np.sin(t), np.zeros(K), np.zeros(K)]) if wind else np.zeros((K, 3))
    return FlightRecord(
        t_s=t, position_m=pos, velocity_m_s=np.gradient(pos, t, axis=0), euler_rad=euler,
        body_rates_rad_s=np.zeros((K, 3)), reference_position_m=ref, motor_forces_N=F,
        motor_speeds_rad_s=np.sqrt(F / 1e-5), wind_force_N=W,
        meta={"controller": "smc", "wind": "gust" if wind else None})


def _check_pngs(paths, out_dir, prefix=""):
    assert [p.name for p in paths] == [prefix + n for n in NAMES]
    for p in paths:
        assert p.parent == out_dir and p.is_file()
        data = p.read_bytes()
        assert len(data) > 1000
        assert data[:8] == PNG_SIGNATURE


def test_write_figures_five_pngs(tmp_path):
    paths = write_figures(synthetic_record(), tmp_path)
    _check_pngs(paths, tmp_path)


def test_write_figures_prefix_no_wind_nan_tail(tmp_path):
    rec = synthetic_record(wind=False)
    rec.position_m[-20:] = np.nan
    rec.motor_forces_N[-20:] = np.nan
    out = tmp_path / "figs"
    paths = write_figures(rec, out, prefix="run1_")
    _check_pngs(paths, out, prefix="run1_")
