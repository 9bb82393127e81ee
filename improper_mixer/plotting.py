"""Figures of the offline experiments, drawn like the paper's (Sec. 6, Figs. 3-6).

Every function takes plain arrays (no learner or plant objects) and writes one PNG, so the same
code draws the offline runs and the ROS graph's recorded runs. matplotlib runs on the Agg backend
(no display needed). Nothing here imports rclpy.
"""
from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ['plot_probabilities', 'plot_c_bar', 'plot_values', 'plot_value_grid', 'plot_learning']

_MAX_POINTS = 4000  # curves longer than this are thinned (every k-th point) before drawing


def _thin(x, *ys):
    n = len(x)
    if n <= _MAX_POINTS:
        return (np.asarray(x),) + tuple(np.asarray(y) for y in ys)
    idx = np.unique(np.r_[np.arange(0, n, int(np.ceil(n / _MAX_POINTS))), n - 1])
    return (np.asarray(x)[idx],) + tuple(np.asarray(y)[idx] for y in ys)


def _mark_switches(ax, switches):
    for i, s in enumerate(switches or ()):
        ax.axvline(s, color='0.4', ls=':', lw=1.2, label='rate switch' if i == 0 else None)


def _save(fig, path):
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _draw_probabilities(ax, iterations, mean, std, names, switches=None, optimum=None):
    mean = np.asarray(mean, dtype=float)
    std = np.asarray(std, dtype=float)
    x, mean, std = _thin(iterations, mean, std)
    colors = plt.rcParams['axes.prop_cycle'].by_key()['color']
    for m, name in enumerate(names):
        c = colors[m % len(colors)]
        ax.plot(x, mean[:, m], color=c, lw=1.5, label=name)
        ax.fill_between(x, np.clip(mean[:, m] - std[:, m], 0, 1), np.clip(mean[:, m] + std[:, m], 0, 1),
                        color=c, alpha=0.2, lw=0)
        if optimum is not None:
            ax.axhline(optimum[m], color=c, ls='--', lw=0.8)
    _mark_switches(ax, switches)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel('iteration (gradient update)')
    ax.set_ylabel('probability (mean ± std over trials)')
    ax.legend(loc='best', fontsize=8)
    ax.grid(alpha=0.3)


def _draw_c_bar(ax, iterations, c_bar_t, c_bar, switches=None):
    x, y = _thin(iterations, c_bar_t)
    ax.plot(x, y, color='C3', lw=1.5, label=r'$\bar c_t$ (mean over trials)')
    ax.axhline(c_bar, color='k', ls='--', lw=1.0, label=rf'$\bar c$ = {c_bar:.3g}')
    _mark_switches(ax, switches)
    ax.set_ylim(0, max(0.05, 1.1 * float(np.max(c_bar_t)) if len(c_bar_t) else 1.0))
    ax.set_xlabel('iteration (gradient update)')
    ax.set_ylabel(r'min probability on supp($\pi^*$)')
    ax.legend(loc='best', fontsize=8)
    ax.grid(alpha=0.3)


def plot_probabilities(path, iterations, mean, std, names, title='', switches=None, optimum=None):
    """Learned probability of each controller over iterations, mean ± std band over trials.

    ``mean``/``std`` have shape (len(iterations), M); ``switches`` are iterations to mark (the
    non-stationary queues' rate changes); ``optimum`` (M,) draws the best mixture as dashed lines.
    """
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    _draw_probabilities(ax, iterations, mean, std, names, switches, optimum)
    ax.set_title(title, fontsize=10)
    return _save(fig, path)


def plot_c_bar(path, iterations, c_bar_t, c_bar, title='', switches=None):
    """The paper's c-bar_t (mean over trials of the running minimum probability on supp(pi*)) and c-bar."""
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    _draw_c_bar(ax, iterations, c_bar_t, c_bar, switches)
    ax.set_title(title, fontsize=10)
    return _save(fig, path)


def plot_learning(path, iterations, mean, std, names, c_bar_t, c_bar, title='', switches=None,
                  optimum=None):
    """Both panels of the paper's figures side by side: (a) probabilities, (b) c-bar_t and c-bar."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(11.5, 4.2))
    _draw_probabilities(a, iterations, mean, std, names, switches, optimum)
    _draw_c_bar(b, iterations, c_bar_t, c_bar, switches)
    a.set_title('(a) learned probabilities', fontsize=10)
    b.set_title(r'(b) $\bar c_t$ and $\bar c$', fontsize=10)
    fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def plot_values(path, iterations, mean, std, references=None, title='', ylabel='value',
                switches=None):
    """Value of the learner's policy over iterations (mean ± std over trials), with horizontal
    reference lines ``references = {label: value}`` (base controllers, LQF, the paper's bound)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    x, mean, std = _thin(iterations, np.asarray(mean, float), np.asarray(std, float))
    ax.plot(x, mean, color='C0', lw=1.5, label='learned mixture')
    ax.fill_between(x, mean - std, mean + std, color='C0', alpha=0.2, lw=0)
    styles = ['--', '-.', ':', (0, (5, 1)), (0, (3, 1, 1, 1))]
    for i, (label, v) in enumerate((references or {}).items()):
        if v is None or not np.isfinite(v):
            continue
        ax.axhline(v, color=f'C{(i % 8) + 1}', ls=styles[i % len(styles)], lw=1.0, label=f'{label} ({v:.3g})')
    _mark_switches(ax, switches)
    ax.set_xlabel('iteration (gradient update)')
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(loc='best', fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_value_grid(path, p1, values, se=None, learned=None, optimum=None, title='',
                    xlabel='probability of the first controller', ylabel='value', curves=None):
    """Value of the mixture (p1, 1 - p1) along the simplex of two controllers.

    ``curves`` = {label: (values, se)} draws several (e.g. one per phase of a schedule);
    ``learned`` / ``optimum`` are p1 values marked with vertical lines.
    """
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    curves = dict(curves or {})
    if values is not None:
        curves = {'value': (values, se), **curves}
    for i, (label, (v, s)) in enumerate(curves.items()):
        v = np.asarray(v, dtype=float)
        ax.plot(p1, v, color=f'C{i}', lw=1.5, marker='.', label=label)
        if s is not None:
            s = np.asarray(s, dtype=float)
            ax.fill_between(p1, v - 2 * s, v + 2 * s, color=f'C{i}', alpha=0.2, lw=0)
    for i, x in enumerate(np.atleast_1d(learned) if learned is not None else ()):
        ax.axvline(x, color='k', lw=1.0, label='learned' if i == 0 else None)
    for i, x in enumerate(np.atleast_1d(optimum) if optimum is not None else ()):
        ax.axvline(x, color='0.5', ls='--', lw=1.0, label='best on grid' if i == 0 else None)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(loc='best', fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)
