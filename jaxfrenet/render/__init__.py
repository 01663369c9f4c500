"""Pictures: scenes, episode animations and the paper's figures (matplotlib; outside ``jit``).

* :mod:`.scene` -- bird's-eye scenes in Cartesian coordinates (bends look like
  bends) and GIF/MP4 animations of an episode: :func:`draw_scene`,
  :func:`rollout_frames`, :func:`animate`, :func:`draw_rollout`;
* :mod:`.frenet` -- drawing in the Frenet frame, the planner's own: the road
  straightened, vehicles as their ``(s, d)`` boxes; episodes keyed as the
  evaluation's (:func:`~.frenet.episode`) and a baseline's lattice for one
  planning step (:func:`~.frenet.lattice_step`);
* :mod:`.figures` -- the case studies beside Table I (:func:`compare_agents`,
  the paper's Fig. 6), the lattice (:func:`lattice_figure`, Fig. 2) and the
  driving corridors (:func:`corridor_figure`, Fig. 3);
* :mod:`.charts` -- Table II as grouped bars with 95 % intervals and the
  paper's values, learning curves with a band over seeds;
* :mod:`.drive` -- two agents driving the same scenario, as a GIF
  (``python -m jaxfrenet.render gif <run_dir>``).

``python -m benchmarks.figures`` makes every figure of ``docs/gallery.md``.
"""
from jaxfrenet.render.figures import compare_agents, corridor_figure, lattice_figure
from jaxfrenet.render.scene import (
           _plt,  # noqa: F401  (pyplot, for the Gymnasium wrapper's frames)
           animate,
           draw_rollout,
           draw_scene,
           rollout_frames,
)

__all__ = ["draw_scene", "rollout_frames", "animate", "draw_rollout", "compare_agents", "lattice_figure",
           "corridor_figure"]
