"""What a long command shows while an episode runs: one progress bar of its simulated time
(tqdm; on a terminal only), and above it each disturbance's first contact and each mode
change as it arrives. The services' own log lines stay behind ``--verbose``."""

from __future__ import annotations

import sys
import threading

from tqdm import tqdm

from comply.launcher.streams import EpisodeStreams

PERIOD_S = 0.25
"""How often the bar and the event lines are brought up to date [s] (wall time)."""


class EpisodeProgress:
    """The bar and the event lines of one episode, fed from its :class:`EpisodeStreams` by a
    thread of its own; a context manager (the bar closes, with a last update, on exit).

    streams: the evaluating process's streams of the episode.
    disturbances: the scenario's disturbances, by index (their ``kind`` names the onset lines).
    file: where the bar and the lines go (default stderr: ``comply eval`` prints its JSON on
        stdout).
    """

    def __init__(self, streams: EpisodeStreams, name: str, disturbances=(), file=None) -> None:
        self.streams = streams
        self.kinds = [d.kind for d in disturbances]
        self.file = sys.stderr if file is None else file
        self._stop = threading.Event()
        self._shown_modes = 0
        self._shown_onsets: set[int] = set()
        self.bar = tqdm(
            total=round(streams.t_end_s, 3),
            desc=name,
            unit="sim s",
            file=self.file,
            disable=None,  # a bar on a terminal; the event lines everywhere
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} sim s [{elapsed}]",
            leave=False,
        )
        self._thread = threading.Thread(target=self._run, name="progress", daemon=True)

    def __enter__(self) -> EpisodeProgress:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.update()
        self.bar.close()

    def _run(self) -> None:
        while not self._stop.wait(PERIOD_S):
            self.update()

    def update(self) -> None:
        """Move the bar to the newest state's time and print what happened since."""
        t = self.streams.t_reached_s
        if t is not None:
            self.bar.n = min(round(t, 3), self.bar.total)
            self.bar.refresh()
        for line in self.new_lines():
            self.bar.write(line, file=self.file)

    def new_lines(self) -> list[str]:
        """The event lines not shown yet, in order of time: onsets and mode changes."""
        lines = []
        for index, t_s in sorted(self.streams.onsets_s().items(), key=lambda kv: kv[1]):
            if index in self._shown_onsets:
                continue
            self._shown_onsets.add(index)
            kind = self.kinds[index] if index < len(self.kinds) else f"disturbance {index}"
            lines.append((t_s, f"{t_s:8.3f} s  {kind} acts on the robot"))
        transitions = self.streams.transitions()
        dt = self.streams.t_end_s / max(self.streams.last_tick, 1)
        for tr in transitions[self._shown_modes :]:
            t_s = tr.effective_tick * dt
            lines.append((t_s, f"{t_s:8.3f} s  mode {tr.mode}: {tr.cause}"))
        self._shown_modes = len(transitions)
        return [text for _, text in sorted(lines)]
