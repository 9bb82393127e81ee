"""``improper-mixer-bag``: inspect, report on and repair bags.

Usage::

    improper-mixer-bag info BAG                 # what `ros2 bag info` prints, from the files
    improper-mixer-bag report BAG [BAG ...] [--out DIR] [--support NAME ...]
    improper-mixer-bag reindex DIR [--keep-original] [--salvage]

``info`` reads the MCAP files whole (every chunk's CRC checked) and shows what they hold; where
``metadata.yaml`` says otherwise (a truncated, lying or still-recording bag) it shows both, and a
damaged bag (not MCAP, corrupt chunks) is named as such with exit status 1. ``report`` refuses
a damaged bag (exit 2) rather than plot part of it.

``report`` decodes the mixer's topics (matched by suffix, so namespaced runs such as
``/queues_equal/mixer/probabilities`` work) and writes PNG plots (matplotlib, Agg) and
``summary.txt``:

* ``probabilities.png``: softmax(theta) per controller over updates (``mixer/probabilities``,
  names from ``layout.dim[0].label``);
* ``selected.png``: the selected controller index over ticks (``mixer/selected``);
* ``returns.png``: episode returns and the per-update mean return (``mixer/progress``);
* ``c_bar.png`` / ``c_bar.csv``: ``c_t = min_{s <= t} min_{m in S} pi_s(m)``, the running minimum
  over updates of the smallest probability over the controllers ``S``, and ``c_bar_t``, its
  average over the given bags (runs), aligned by update index: the statistic of
  :mod:`improper_mixer.experiments`. ``S`` is ``--support``, else the known support of the best
  mixture of the run's scenario, else the controllers the final mixture gives > 0.05 (the rule
  of ``improper-mixer-run``).

With several bags the per-run plots are prefixed with each bag's name.
"""
from __future__ import annotations

import argparse
import datetime
import math
import pathlib
import sys
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .reader import BagInfo, bag_info, lock_holder, match_topics, read_messages
from .writer import reindex

__all__ = ['main', 'format_info', 'inspect', 'running_min_support', 'c_bar', 'load_run', 'report']


# --------------------------------------------------------------------------------- info
def _size(n: int) -> str:
    value = float(n)
    for unit in ('B', 'KiB', 'MiB', 'GiB'):
        if value < 1024 or unit == 'GiB':
            return f'{value:.1f} {unit}' if unit != 'B' else f'{int(value)} B'
        value /= 1024
    return f'{n} B'


def _stamp(ns: int) -> str:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    text = datetime.datetime.fromtimestamp(sec).strftime('%b %d %Y %H:%M:%S')
    return f'{text}.{nsec:09d} ({sec}.{nsec:09d})'


def format_info(info: BagInfo, claimed: Optional[BagInfo] = None,
                recording_pid: Optional[int] = None) -> str:
    """The text of ``ros2 bag info`` for a bag.

    Parameters
    ----------
    info : BagInfo
        What to show: the counts of the files themselves (see :func:`inspect`).
    claimed : BagInfo, optional
        What ``metadata.yaml`` says; where its counts differ, both are shown.
    recording_pid : int, optional
        The process recording the bag right now (its lock holder), if any.
    """
    claimed_topics = {t.name: t.message_count for t in claimed.topics} if claimed else {}
    width = 19  # `ros2 bag info` aligns values after 'Topic information: '
    lines = ['']
    files = [f.name for f in info.files]
    lines.append(f"{'Files:':<{width}}{files[0]}")
    lines += [' ' * width + name for name in files[1:]]
    lines.append(f"{'Bag size:':<{width}}{_size(info.size)}")
    lines.append(f"{'Storage id:':<{width}}{info.storage_id}")
    lines.append(f"{'ROS Distro:':<{width}}{info.ros_distro or 'unknown'}")
    duration = info.duration_ns
    lines.append(f"{'Duration:':<{width}}{duration // 1_000_000_000}."
                 f'{duration % 1_000_000_000:09d}s')
    lines.append(f"{'Start:':<{width}}{_stamp(info.start_ns)}")
    lines.append(f"{'End:':<{width}}{_stamp(info.end_ns)}")
    messages = f'{info.message_count}'
    if claimed is not None and claimed.message_count != info.message_count:
        messages += f' (metadata.yaml says {claimed.message_count})'
    lines.append(f"{'Messages:':<{width}}{messages}")

    def count(topic):
        said = claimed_topics.get(topic.name, 0)
        if claimed is None or said == topic.message_count:
            return str(topic.message_count)
        return f'{topic.message_count} (metadata.yaml says {said})'

    listed = list(info.topics) + [  # topics only metadata.yaml knows
        type(t)(t.name, t.type, 0, t.serialization_format) for t in (claimed.topics if claimed
                                                                     else [])
        if t.name not in {i.name for i in info.topics}]
    topics = [f'Topic: {t.name} | Type: {t.type} | Count: {count(t)} | '
              f'Serialization Format: {t.serialization_format}' for t in listed]
    lines.append(f"{'Topic information:':<{width}}{topics[0] if topics else ''}")
    lines += [' ' * width + t for t in topics[1:]]
    lines.append(f"{'Service:':<{width}}0")
    lines.append('Service information: ')
    if info.custom_data:
        pairs = ', '.join(f'{k}={v if len(v) <= 40 else v[:37] + "..."}'
                          for k, v in sorted(info.custom_data.items()))
        lines.append(f"{'Run parameters:':<{width}}{pairs}")
    notes = []
    if recording_pid:
        notes.append(f'being recorded by process {recording_pid}: the counts grow until it '
                     f'stops' if recording_pid > 0 else 'being recorded by another process')
    if claimed is not None and _differs(info, claimed):
        notes.append('the counts shown are what the MCAP files hold; metadata.yaml differs'
                     + ('' if info.problems else
                        ' (run `improper-mixer-bag reindex` to rebuild it)'))
    if not info.finished and not info.problems:
        notes.append('unfinished MCAP (writer stopped without closing, or still recording): '
                     'run `improper-mixer-bag reindex` once it has stopped')
    notes += [f'DAMAGED: {p}' for p in info.problems]
    for i, note in enumerate(notes):
        lines.append(f"{'Note:' if i == 0 else '':<{width}}{note}")
    return '\n'.join(lines) + '\n'


def _differs(info: BagInfo, claimed: BagInfo) -> bool:
    return (info.message_count != claimed.message_count
            or {t.name: t.message_count for t in info.topics if t.message_count}
            != {t.name: t.message_count for t in claimed.topics if t.message_count})


def inspect(path) -> Tuple[BagInfo, Optional[BagInfo]]:
    """(what the files hold, what ``metadata.yaml`` says or None) of a bag.

    The files are read whole, every chunk's CRC checked (:func:`bag_info` with ``verify``), so
    a truncated, lying or corrupt bag shows its true counts and its damage.
    """
    real = bag_info(path, from_files=True, verify=True)
    claimed = None
    if pathlib.Path(path).is_dir():
        claimed = bag_info(path)
        real.ros_distro = real.ros_distro or claimed.ros_distro
    return real, claimed


def _check_intact(info: BagInfo) -> None:
    if info.problems:
        raise ValueError(f'bag {info.path} is damaged, its data cannot be trusted: '
                         f'{info.problems[0]}'
                         + (f' (and {len(info.problems) - 1} more)' if len(info.problems) > 1
                            else ''))


# ------------------------------------------------------------------------------- report
def running_min_support(probabilities: np.ndarray, columns: Optional[Sequence[int]] = None):
    """``c_t = min_{s <= t} min_{m in columns} p_s(m)`` for an (updates, M) array."""
    probabilities = np.asarray(probabilities, dtype=float)
    if probabilities.ndim != 2 or probabilities.shape[0] == 0:
        return np.zeros(0)
    cols = probabilities if columns is None else probabilities[:, list(columns)]
    return np.minimum.accumulate(cols.min(axis=1))


def c_bar(runs: Sequence[np.ndarray]) -> np.ndarray:
    """Average of several runs' ``c_t`` over the updates every run reached (NaN elsewhere)."""
    runs = [np.asarray(r, dtype=float) for r in runs if len(r)]
    if not runs:
        return np.zeros(0)
    length = max(len(r) for r in runs)
    stack = np.full((len(runs), length), np.nan)
    for i, r in enumerate(runs):
        stack[i, :len(r)] = r
    with np.errstate(invalid='ignore'):
        counts = np.sum(~np.isnan(stack), axis=0)
        return np.where(counts > 0, np.nansum(stack, axis=0) / np.maximum(counts, 1), np.nan)


def _deserialize(msg):
    from rclpy.serialization import deserialize_message

    from ..ros_types import message_class
    return deserialize_message(msg.data, message_class(msg.type))


def load_run(path) -> Dict[str, object]:
    """Decode the mixer topics of one bag.

    Returns
    -------
    dict
        ``info`` (BagInfo), ``names`` (controller names), ``probabilities`` (updates x M),
        ``selected`` (tick indices), ``selected_names``, ``progress`` (rows iteration,
        episode, mean_return, last_return) and the matched topic names.
    """
    info = bag_info(path, from_files=True, verify=True)
    _check_intact(info)
    recorded = [t.name for t in info.topics]

    def find(suffix):
        try:
            return match_topics(recorded, [suffix])
        except ValueError:
            return []

    run: Dict[str, object] = {'info': info, 'names': [], 'probabilities': np.zeros((0, 0)),
                              'selected': np.zeros(0, dtype=int), 'selected_names': {},
                              'progress': np.zeros((0, 4))}
    topics = {key: find(suffix) for key, suffix in (
        ('probabilities', 'mixer/probabilities'), ('selected', 'mixer/selected'),
        ('progress', 'mixer/progress'))}
    run['topics'] = topics
    wanted = [t for ts in topics.values() for t in ts]
    probs, selected, progress = [], [], []
    names: List[str] = []
    selected_names: Dict[int, str] = {}
    for msg in read_messages(path, wanted) if wanted else []:
        value = _deserialize(msg)
        if msg.topic in topics['probabilities']:
            if value.layout.dim and value.layout.dim[0].label:
                names = [n.strip() for n in value.layout.dim[0].label.split(',')]
            probs.append(list(value.data))
        elif msg.topic in topics['selected']:
            if value.position:
                index = int(round(value.position[0]))
                selected.append(index)
                if value.name:
                    selected_names[index] = value.name[0]
        elif msg.topic in topics['progress']:
            fields = dict(zip(value.name, value.position))
            progress.append([fields.get(k, math.nan) for k in
                             ('iteration', 'episode', 'mean_return', 'last_return')])
    if probs:
        width = max(len(p) for p in probs)
        run['probabilities'] = np.array([p + [math.nan] * (width - len(p)) for p in probs])
        if len(names) != width:
            names = [selected_names.get(i, f'controller_{i}') for i in range(width)]
    run['names'] = names
    run['selected'] = np.array(selected, dtype=int)
    run['selected_names'] = selected_names
    run['progress'] = np.array(progress, dtype=float).reshape(-1, 4)
    return run


def _support_columns(names: List[str], support: Optional[Sequence[str]],
                     run: Optional[Dict[str, object]] = None) -> Tuple[List[int], str]:
    """Controller columns ``c_t`` is taken over, and where that choice comes from.

    ``--support`` names them; otherwise, as ``improper-mixer-run`` does for ``result.json``, the
    known support of the best mixture for the run's scenario (``custom_data`` key ``scenario``,
    :data:`improper_mixer.experiments.SPECS`), else the controllers the final mixture gives
    more than 0.05.
    """
    if support:
        wanted = [s.strip() for item in support for s in item.split(',') if s.strip()]
        missing = [s for s in wanted if s not in names]
        if missing:
            raise ValueError(f'--support names {missing} are not controllers of the run '
                             f'({", ".join(names) or "no mixer/probabilities recorded"})')
        return [names.index(s) for s in wanted], '--support'
    info = run.get('info') if run else None
    scenario = info.custom_data.get('scenario') if info is not None else None
    if scenario:
        try:
            from ..experiments import SPECS
            spec = SPECS.get(scenario)
            cols = [names.index(n) for n in (spec.support or ()) if n in names] if spec else []
            if cols:
                return cols, f'scenario {scenario}'
        except Exception:  # noqa: BLE001 - the offline module is optional here
            pass
    final = np.asarray(run['probabilities'])[-1] if run is not None else np.zeros(0)
    cols = [i for i, p in enumerate(final) if p > 0.05] or list(range(len(names)))
    return cols, 'final probability > 0.05'


def report(bags: Sequence, out, support: Optional[Sequence[str]] = None) -> List[pathlib.Path]:
    """Write the plots and ``summary.txt`` of one or more runs; returns the files written."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written: List[pathlib.Path] = []
    runs = [load_run(b) for b in bags]
    labels = [pathlib.Path(b).resolve().name for b in bags]
    summary = []
    c_runs = []

    def save(fig, name):
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)

    for label, run in zip(labels, runs):
        prefix = f'{label}_' if len(runs) > 1 else ''
        info: BagInfo = run['info']
        probs, names = run['probabilities'], run['names']
        summary.append(f'bag: {info.path}')
        summary.append(f'duration_s: {info.duration_ns / 1e9:.9f}')
        summary.append(f'messages: {info.message_count}')
        for t in info.topics:
            summary.append(f'  {t.name} [{t.type}]: {t.message_count}')
        for key, value in sorted(info.custom_data.items()):
            summary.append(f'run.{key}: {value}')
        summary.append(f'updates: {len(probs)}')
        summary.append(f'ticks: {len(run["selected"])}')
        summary.append(f'progress_messages: {len(run["progress"])}')
        if len(run['progress']):
            summary.append(f'last_episode: {int(run["progress"][-1, 1])}')
        if len(probs):
            columns, origin = _support_columns(names, support, run)
            c_t = running_min_support(probs, columns)
            c_runs.append(c_t)
            final = ', '.join(f'{n}={p:.6f}' for n, p in zip(names, probs[-1]))
            summary.append(f'final_probabilities: {final}')
            summary.append(f'support: {", ".join(names[i] for i in columns)} ({origin})')
            summary.append(f'c_t_final: {c_t[-1]:.6g}')
            fig, ax = plt.subplots(figsize=(7, 4))
            for i, name in enumerate(names):
                ax.plot(np.arange(len(probs)), probs[:, i], label=name)
            ax.set(xlabel='update', ylabel='probability', title='controller probabilities',
                   ylim=(0, 1))
            ax.legend(loc='best', fontsize='small')
            save(fig, f'{prefix}probabilities.png')
        if len(run['selected']):
            sel = run['selected']
            fig, ax = plt.subplots(figsize=(7, 3))
            ax.step(np.arange(len(sel)), sel, where='post', linewidth=0.8)
            ticks = sorted(set(sel.tolist()) | set(range(len(names))))
            ax.set_yticks(ticks)
            ax.set_yticklabels([run['selected_names'].get(i, names[i] if i < len(names)
                                                          else str(i)) for i in ticks])
            ax.set(xlabel='tick', ylabel='selected controller', title='selected controller')
            save(fig, f'{prefix}selected.png')
            counts = np.bincount(sel[sel >= 0]) if (sel >= 0).any() else np.zeros(0, int)
            summary.append('selections: ' + ', '.join(
                f'{run["selected_names"].get(i, str(i))}={c}' for i, c in enumerate(counts)))
        if len(run['progress']):
            prog = run['progress']
            fig, ax = plt.subplots(figsize=(7, 4))
            if np.isfinite(prog[:, 3]).any():
                ax.plot(prog[:, 1], prog[:, 3], '.', markersize=3, label='last return')
            ax.plot(prog[:, 1], prog[:, 2], '.-', label='mean return (update)')
            ax.set(xlabel='episode', ylabel='return', title='episode returns')
            ax.legend(loc='best', fontsize='small')
            save(fig, f'{prefix}returns.png')
            summary.append(f'final_mean_return: {prog[-1, 2]:.6g}')
        for key in ('probabilities', 'selected', 'progress'):
            if not run['topics'][key]:
                summary.append(f'note: no mixer/{key} topic recorded')
        summary.append('')
    if c_runs:
        mean = c_bar(c_runs)
        fig, ax = plt.subplots(figsize=(7, 4))
        for label, c_t in zip(labels, c_runs):
            if len(c_runs) > 1:
                ax.plot(np.arange(len(c_t)), c_t, linewidth=0.6, alpha=0.5)
        ax.plot(np.arange(len(mean)), mean, linewidth=2, label='c_bar_t')
        if np.all(mean[np.isfinite(mean)] > 0):
            ax.set_yscale('log')
        ax.set(xlabel='update', ylabel='c_t', title='running min of the smallest probability')
        ax.legend(loc='best', fontsize='small')
        save(fig, 'c_bar.png')
        csv = out / 'c_bar.csv'
        rows = ['update,c_bar' + ''.join(f',c_{label}' for label in labels)]
        for t in range(len(mean)):
            cells = [f'{c[t]:.9g}' if t < len(c) else '' for c in c_runs]
            rows.append(f'{t},{mean[t]:.9g},' + ','.join(cells))
        csv.write_text('\n'.join(rows) + '\n')
        written.append(csv)
        summary.append(f'runs: {len(c_runs)}')
        summary.append(f'c_bar_final: {mean[-1]:.6g}')  # c_bar_t at the last update (mean)
        summary.append(f'c_bar_min_over_runs: {min(c[-1] for c in c_runs):.6g}')
    path = out / 'summary.txt'
    path.write_text('\n'.join(summary) + '\n')
    written.append(path)
    return written


# ----------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='improper-mixer-bag',
                                     description='Inspect, report on and repair MCAP bags.')
    sub = parser.add_subparsers(dest='command', required=True)
    p_info = sub.add_parser('info', help='print what `ros2 bag info` prints')
    p_info.add_argument('bag', help='bag directory or .mcap file')
    p_info.add_argument('--from-files', action='store_true',
                        help='show only what the MCAP files hold (without metadata.yaml)')
    p_report = sub.add_parser('report', help='plots and summary.txt of one or more runs')
    p_report.add_argument('bags', nargs='+', metavar='BAG')
    p_report.add_argument('--out', help='output directory (default <first bag>_report)')
    p_report.add_argument('--support', nargs='+', metavar='NAME',
                          help="controllers c_t is taken over (default: the scenario's support)")
    p_reindex = sub.add_parser('reindex', help='rebuild metadata.yaml (and finish the MCAP)')
    p_reindex.add_argument('directory')
    p_reindex.add_argument('--keep-original', action='store_true',
                           help='keep a rewritten MCAP as <file>.unfinished (or .orig)')
    p_reindex.add_argument('--salvage', action='store_true',
                           help='rewrite a file with corrupt chunks without them (their '
                                'messages are lost) instead of refusing')
    return parser


def main(args: Optional[List[str]] = None) -> int:
    """Entry point of ``improper-mixer-bag``; ``args`` excludes the program name."""
    opts = build_parser().parse_args(sys.argv[1:] if args is None else args)
    try:
        if opts.command == 'info':
            real, claimed = inspect(opts.bag)
            holder = lock_holder(opts.bag) if pathlib.Path(opts.bag).is_dir() else None
            sys.stdout.write(format_info(real, None if opts.from_files else claimed, holder))
            if real.problems:
                print(f'improper-mixer-bag: error: {opts.bag} is damaged: {real.problems[0]}',
                      file=sys.stderr)
                return 1
        elif opts.command == 'report':
            first = pathlib.Path(opts.bags[0])
            out = opts.out or str(first.with_name(first.stem + '_report')
                                  if first.is_file() else first.parent / (first.name + '_report'))
            for path in report(opts.bags, out, opts.support):
                print(path)
        elif opts.command == 'reindex':
            doc = reindex(opts.directory, keep_original=opts.keep_original,
                          salvage=opts.salvage)
            print(f"reindexed {opts.directory}: {doc['message_count']} messages on "
                  f"{len(doc['topics_with_message_count'])} topics")
    except (OSError, ValueError) as exc:  # missing, damaged, busy, unreadable or read-only
        print(f'improper-mixer-bag: error: {exc}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
