"""Reconfiguration around failed agents (``[faults] reconfigure = true``): new graphs that avoid them.

:func:`reconfigure` excludes the given agents and repairs both graphs of the scenario's agents:

- **Communication graph:** :meth:`control.formation.Formation.without`. Every follower that listened to an
  excluded agent takes a new in-neighbour triple from its Delaunay link in the triangulation of the
  reference positions of the agents not excluded (of the link triangles that hold it strictly, the one whose
  smallest barycentric weight is largest); the others keep theirs. An excluded follower keeps its entry,
  listening to the three leaders (weights α, its barycentric coordinates in the leading triangle), so its
  row influences nobody and never needs revising.
- **Localization graph:** measurements of or by an excluded agent are dropped (its sensor, or the motion the
  filter predicts for it, can no longer be trusted). A follower the filter can then no longer localise
  (``sim.scenario.rules.localizable``: its chain of measurements to a leader ran through an excluded agent)
  also measures its in-neighbour fewest hops from the leaders in the new communication graph (the nearest
  of those), the chain rule of ``cdcl generate``, unless it already measures an agent nearer the leaders:
  taken in increasing hops, each then measures an agent that is localised, so by induction on the hops
  each has a chain to a leader. They are taken one at a time and only while still lost, so a follower whose
  chain another's new measurement restores keeps its measures, as do the followers still localised.
- **Validation:** the new entries go through ``cdcl check``'s rules: the agent rules of ``sim/scenario/keys.py``
  (three distinct existing in-neighbours, measured agents that exist, nobody listing itself) over all agents,
  and the localisability rule of ``sim/scenario/rules.py`` over the agents not excluded; the geometry (each
  triple holds its follower strictly, every follower reached from the leaders) is the Formation's.

Leaders cannot be excluded: their triangle defines the deformation (and they localise by GPS, not by the
relative measurements a detector watches). When no valid reconfiguration exists, :class:`ReconfigurationError`
names the follower and why.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, NamedTuple

import numpy as np

from control.formation import Formation, FormationError
from control.graphs import in_neighbor_depth
from estimator import registry
from sim.scenario.config import AgentSpec, EstimatorConfig, ScenarioError
from sim.scenario.keys import read_agents
from sim.scenario.rules import check_localization, localizable

__all__ = ["Reconfiguration", "ReconfigurationError", "reconfigure"]


class ReconfigurationError(ScenarioError):
    """No valid graph avoids the excluded agents; the one-line message names the follower and the rule."""


class Reconfiguration(NamedTuple):
    """What :func:`reconfigure` returns; unpacks as ``agents, formation, changes``.

    Attributes
    ----------
    agents : tuple of AgentSpec
        Every agent, sorted by id, with the new ``in_neighbors`` and ``measures`` (an excluded follower:
        the leaders, and no measures).
    formation : Formation
        The formation of those graphs, its ``inactive`` the excluded followers.
    changes : dict
        ``"excluded"``: the ids excluded; ``"in_neighbors"`` and ``"measures"``: follower id ->
        ``{"old": [...], "new": [...]}`` for every follower whose list changed.
    """

    agents: tuple[AgentSpec, ...]
    formation: Formation
    changes: dict[str, Any]


def reconfigure(
    agents: tuple[AgentSpec, ...], excluded_ids: Iterable[int], kind: str, source: str = "reconfiguration"
) -> Reconfiguration:
    """Exclude the agents ``excluded_ids`` and repair the communication and localization graphs (module docstring).

    Parameters
    ----------
    agents : tuple of AgentSpec
        The scenario's agents (``Scenario.agents``), or those of an earlier reconfiguration: exclusions
        accumulate when the earlier excluded ids are passed again.
    excluded_ids : iterable of int
        Ids of the agents to exclude (followers).
    kind : str
        The estimator kind, for which chains of measurements localise (either way for a filter that corrects
        the target: ``estimator.registry.Capabilities.corrects_target``).
    source : str
        What error messages start with (the scenario file's name in a run).

    Returns
    -------
    Reconfiguration

    Raises
    ------
    ReconfigurationError
        An excluded id that is no agent or a leader's; an affected follower that no triangle of its new
        Delaunay link holds strictly; a new graph that breaks a rule of ``cdcl check``.
    """
    agents = tuple(sorted(agents, key=lambda a: a.id))
    excluded = sorted({int(i) for i in excluded_ids})
    what = f"{source}: excluding agent(s) {', '.join(map(str, excluded))}"
    by_id = {a.id: a for a in agents}
    for i in excluded:
        if i not in by_id:
            raise ReconfigurationError(f"{what}: no agent has id {i} (existing ids: {', '.join(map(str, by_id))})")
        if by_id[i].role == "leader":
            raise ReconfigurationError(
                f"{what}: agent {i} is a leader; the leaders' triangle defines the deformation, so a failed "
                "leader cannot be reconfigured around"
            )
    ids = np.array([a.id for a in agents], dtype=np.int64)
    row = {int(i): k for k, i in enumerate(ids)}
    try:
        before = Formation(
            ids,
            np.array([a.position for a in agents]).reshape(-1, 2),
            tuple(a.id for a in agents if a.role == "leader"),
            {a.id: a.in_neighbors for a in agents if a.role == "follower"},
            anchor_ids=tuple(a.id for a in agents if a.role == "anchor"),
        )
        formation, _ = before.without([row[i] for i in excluded])
    except FormationError as err:
        raise _error(what, err, by_id) from None

    gone = set(excluded)
    measures = {a.id: () if a.id in gone else tuple(j for j in a.measures if j not in gone) for a in agents}
    _complete_chains(agents, formation, measures, gone, kind, row)

    new = tuple(
        AgentSpec(a.id, a.role, a.position, formation.in_neighbors.get(a.id, ()), measures[a.id], a.index)
        for a in agents
    )
    try:  # cdcl check's rules: the agent entries, then localisability of the agents not excluded
        raw = [
            {"id": a.id, "role": a.role, "position": a.position.tolist(), "in_neighbors": list(a.in_neighbors),
             "measures": list(a.measures)} if a.role == "follower" else
            {"id": a.id, "role": a.role, "position": a.position.tolist()}
            for a in sorted(new, key=lambda a: (a.index, a.id))
        ]  # fmt: skip
        checked = read_agents(raw, what)
        check_localization(
            tuple(a for a in checked if a.id not in gone), {"estimator": EstimatorConfig(kind=kind)}, what
        )
    except ScenarioError as err:
        raise ReconfigurationError(str(err)) from None
    checked = tuple(
        AgentSpec(a.id, a.role, a.position, a.in_neighbors, a.measures, by_id[a.id].index) for a in checked
    )  # the file's entry positions, for later messages

    changes: dict[str, Any] = {"excluded": excluded, "in_neighbors": {}, "measures": {}}
    for a in checked:
        old = by_id[a.id]
        for key in ("in_neighbors", "measures"):
            if getattr(a, key) != getattr(old, key):
                changes[key][a.id] = {"old": list(getattr(old, key)), "new": list(getattr(a, key))}
    return Reconfiguration(checked, formation, changes)


def _complete_chains(
    agents: tuple[AgentSpec, ...],
    formation: Formation,
    measures: dict[int, tuple[int, ...]],
    gone: set[int],
    kind: str,
    row: dict[int, int],
) -> None:
    """Add, in place, the chain rule's measurement to the active followers the filter no longer localises.

    They are taken in increasing hops from the leaders (those that measure no other lost follower first) and
    each only if still lost, so one whose chain a new measurement of another has restored keeps its measures.
    By induction on the hops every one ends localised: when a follower is taken, every agent fewer hops from
    the leaders already is, and it measures one of them (or is given its in-neighbour that is).
    """
    if not registry.get(kind).capabilities().needs_measurements:  # the reference localises every agent
        return
    active = [a for a in agents if a.id not in gone]

    def lost_now() -> set[int]:
        specs = tuple(AgentSpec(a.id, a.role, a.position, a.in_neighbors, measures[a.id], a.index) for a in active)
        return {a.id for a, ok in zip(specs, localizable(specs, kind), strict=True) if not ok}

    lost = lost_now()
    if not lost:
        return
    followers = formation.follower_index
    triples = np.array([[row[j] for j in formation.in_neighbors[int(formation.ids[k])]] for k in followers])
    hops = in_neighbor_depth(formation.n_agents, formation.gps_index, followers, triples)
    ref = formation.reference
    for i in sorted(lost, key=lambda i: (hops[row[i]], bool(lost & set(measures[i])), i)):
        if i not in lost_now():
            continue
        if any(hops[row[j]] < hops[row[i]] for j in measures[i]):
            continue  # it measures an agent nearer the leaders, localised by now (docstring)
        nbrs = np.array([row[j] for j in formation.in_neighbors[i]])
        dist = np.linalg.norm(ref[nbrs] - ref[row[i]], axis=1)
        toward = int(formation.ids[nbrs[np.lexsort((dist, hops[nbrs]))[0]]])  # fewest hops, nearest of equals
        measures[i] = tuple(sorted({*measures[i], toward}))


def _error(what: str, err: FormationError, by_id: dict[int, AgentSpec]) -> ReconfigurationError:
    agent = by_id.get(err.agent_id) if err.agent_id is not None else None
    key = "agents" if agent is None else f"agents[{agent.index}]"
    if err.field and agent is not None:
        key += f".{err.field}"
    return ReconfigurationError(f"{what}: {key}: {err}")
