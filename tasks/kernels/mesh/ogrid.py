"""Quad cross-section templates on the unit disk, and sweeping them into hexahedra.

``ogrid``: the butterfly template -- a square core of ``n x n`` quads and ``m``
radial layers from the square to the circle, ``4 n`` nodes around. ``annulus``:
``m`` radial layers between an inner and an outer circle (for tubes).

A template is a dict: ``uv (T, 2)`` node positions on the unit disk (the
annulus's inner circle has radius 0 in its ``rho``), ``rho (T,)`` the blend
from the inner boundary (0: the square core's edge or the hole) to the outer
circle (1), ``ring (T,)`` the node's angular index for ring nodes (-1 in the
core), ``theta (4n,)`` the ring angles, ``quads (Q, 4)`` counter-clockwise,
``outer`` and ``inner`` the ids of boundary nodes.
"""

from __future__ import annotations

import numpy as np


def ogrid_template(n: int, m: int, *, core: float = 0.55) -> dict:
    """The O-grid: ``n x n`` core quads in ``[-core, core]^2`` and ``m`` layers to the unit circle.

    Parameters
    ----------
    n : core quads per side (>= 1); ``4 n`` nodes around the circle
    m : radial layers (>= 1)
    core : half-width of the square core (unit-disk radii)
    """
    n, m = int(n), int(m)
    if n < 1 or m < 1:
        raise ValueError(f"ogrid needs n >= 1 and m >= 1; got n={n}, m={m}")
    g = np.linspace(-core, core, n + 1)
    cx, cy = np.meshgrid(g, g)  # (n+1, n+1): rows y, cols x
    core_uv = np.stack([cx.ravel(), cy.ravel()], axis=1)
    cid = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    quads = [np.stack([cid[:-1, :-1].ravel(), cid[:-1, 1:].ravel(), cid[1:, 1:].ravel(), cid[1:, :-1].ravel()], 1)]
    # the square's boundary, counter-clockwise from the corner (core, -core)
    ring_ids = np.r_[cid[:, n], cid[n, n - 1::-1], cid[n - 1::-1, 0], cid[0, 1:n]]
    theta = -np.pi / 4 + 2 * np.pi * np.arange(4 * n) / (4 * n)
    circle = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    square = core_uv[ring_ids]
    uv = [core_uv]
    rho = [np.zeros(len(core_uv))]
    ring = [np.full(len(core_uv), -1)]
    ring[0][ring_ids] = np.arange(4 * n)
    layer_ids = [ring_ids]
    nxt = len(core_uv)
    for layer in range(1, m + 1):
        w = layer / m
        uv.append((1 - w) * square + w * circle)
        rho.append(np.full(4 * n, w))
        ring.append(np.arange(4 * n))
        ids = nxt + np.arange(4 * n)
        nxt += 4 * n
        a, b = layer_ids[-1], ids
        quads.append(np.stack([a, b, np.roll(b, -1), np.roll(a, -1)], axis=1))
        layer_ids.append(ids)
    return {"uv": np.concatenate(uv), "rho": np.concatenate(rho), "ring": np.concatenate(ring),
            "theta": theta, "quads": np.concatenate(quads), "outer": layer_ids[-1],
            "inner": np.zeros(0, np.int64), "kind": "ogrid", "m": m, "n_around": 4 * n}


def annulus_template(n_around: int, m: int) -> dict:
    """``m`` radial layers between the hole (``rho`` 0) and the outer circle (``rho`` 1)."""
    n_around, m = int(n_around), int(m)
    if n_around < 4 or m < 1:
        raise ValueError(f"annulus needs n_around >= 4 and m >= 1; got {n_around}, {m}")
    theta = 2 * np.pi * np.arange(n_around) / n_around
    rho = np.repeat(np.arange(m + 1) / m, n_around)
    ids = np.arange((m + 1) * n_around).reshape(m + 1, n_around)
    quads = np.concatenate([np.stack([ids[k], ids[k + 1], np.roll(ids[k + 1], -1), np.roll(ids[k], -1)], axis=1)
                            for k in range(m)])
    uv = np.stack([np.cos(np.tile(theta, m + 1)), np.sin(np.tile(theta, m + 1))], axis=1) * (0.5 + 0.5 * rho)[:, None]
    return {"uv": uv, "rho": rho, "ring": np.tile(np.arange(n_around), m + 1), "theta": theta, "quads": quads,
            "outer": ids[-1], "inner": ids[0], "kind": "annulus", "m": m, "n_around": n_around}


def place_section(template: dict, r_outer: np.ndarray, r_inner: np.ndarray | None) -> np.ndarray:
    """Template nodes in a station's plane, ``(T, 2)`` mm (u, v) about the station's centre.

    ``r_outer`` (and ``r_inner`` for the annulus) are the contour's radii at the
    template's ring angles, ``(4n,)`` mm. O-grid nodes are scaled radially by
    the contour radius in their own direction; ring nodes use their ring angle's
    radius, so the outer ring lies on the contour.
    """
    uv = template["uv"]
    theta = template["theta"]
    if template["kind"] == "annulus":
        ring = template["ring"]
        rad = r_inner[ring] + template["rho"] * (r_outer[ring] - r_inner[ring])
        return np.stack([np.cos(theta[ring]), np.sin(theta[ring])], axis=1) * rad[:, None]
    ang = np.arctan2(uv[:, 1], uv[:, 0])
    # periodic interpolation of the radius at any angle
    th = np.r_[theta, theta[0] + 2 * np.pi]
    rr = np.r_[r_outer, r_outer[0]]
    r_at = np.interp(np.mod(ang - theta[0], 2 * np.pi) + theta[0], th, rr)
    out = uv * r_at[:, None]
    ring = template["ring"]
    # ring nodes: blend the square-edge position (scaled in its own direction) to the contour point
    ring_nodes = (ring >= 0) & (template["rho"] > 0)
    k = ring[ring_nodes]
    w = template["rho"][ring_nodes]
    sq_scaled = out[_square_ids(template)][k]
    contour = np.stack([np.cos(theta[k]), np.sin(theta[k])], axis=1) * r_outer[k][:, None]
    out[ring_nodes] = (1 - w)[:, None] * sq_scaled + w[:, None] * contour
    return out


def _square_ids(template: dict) -> np.ndarray:
    ring = template["ring"]
    core = np.nonzero((ring >= 0) & (template["rho"] == 0))[0]
    ids = np.empty(template["n_around"], np.int64)
    ids[ring[core]] = core
    return ids


def sweep(sections: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Hexahedra between consecutive stations.

    Parameters
    ----------
    sections : (S, T, 3) node positions of each station
    quads : (Q, 4) counter-clockwise quads of the template

    Returns
    -------
    (Q (S - 1), 8) node ids into ``sections.reshape(-1, 3)``, VTK order
    """
    s, t = sections.shape[:2]
    off = (np.arange(s - 1) * t)[:, None, None]
    q = quads[None]
    return np.concatenate([q + off, q + off + t], axis=2).reshape(-1, 8)
