"""The turn-aware state graph in CSR form, for scipy.sparse.csgraph.

States ``0..E-1`` are the directed edges, numbered in order of their head node (state s =
"at node ``state_node[s]``, arrived along edge ``state_edge[s]``"), so that the reduction
from state distances to J per node is one contiguous ``minimum.reduceat``; states
``E..E+V-1`` are "at node v with no incoming edge" (where a path starts). Moving on from
state e1 = (a, b) along e2 = (b, c) costs ``c[e2] + lam * turn(e1, e2)``; from the start
state of v along e = (v, x) it costs ``c[e]`` (the first edge carries no turn penalty).

The topology is built once per field; :meth:`TurnGraph.matrix` only fills in the weights.
:meth:`TurnGraph.sub_matrix` cuts the graph down to the states at a set of nodes (plus some
start states) straight from the CSR arrays, and :meth:`TurnGraph.sub_node_min` reduces a
search on such a sub-graph to J per node. The transpose (for searches toward a goal) reuses
the same weights through a fixed permutation (:meth:`TurnGraph.transpose`).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from planner.field import Field

__all__ = ["TurnGraph"]


def _ranges(lo: np.ndarray, ln: np.ndarray, total: int) -> np.ndarray:
    """The concatenation of ``arange(lo[i], lo[i] + ln[i])`` over i."""
    return np.repeat(lo - (np.cumsum(ln) - ln), ln) + np.arange(total)


class TurnGraph:
    """The turn-aware graph of a field (topology only; weights per call).

    Parameters
    ----------
    f : Field
    turn_deg : float
        Turns of this angle or more are penalised.
    """

    def __init__(self, f: Field, turn_deg: float = 90.0) -> None:
        E, V = f.n_edges, f.n_nodes
        self.n_edges, self.n_nodes = E, V
        self.n_states = E + V
        ptr = f.out_ptr
        # edge -> edge transitions: e1 = (a, b), e2 in out(b)
        deg_head = (ptr[1:] - ptr[:-1])[f.dst]
        t_from = np.repeat(np.arange(E), deg_head)
        starts = ptr[f.dst]
        offs = np.arange(len(t_from)) - np.repeat(np.cumsum(deg_head) - deg_head, deg_head)
        t_to = np.repeat(starts, deg_head) + offs
        d1 = f.xy_m[f.dst[t_from]] - f.xy_m[f.src[t_from]]
        d2 = f.xy_m[f.dst[t_to]] - f.xy_m[f.src[t_to]]
        cos = np.einsum("ij,ij->i", d1, d2) / (np.hypot(d1[:, 0], d1[:, 1])
                                               * np.hypot(d2[:, 0], d2[:, 1]))
        turn = cos <= math.cos(math.radians(turn_deg)) + 1e-9
        # start-state transitions (edge ids for now)
        s_from = E + f.src
        s_to = np.arange(E)
        e_from = np.concatenate([t_from, s_from]).astype(np.int64)
        e_to = np.concatenate([t_to, s_to]).astype(np.int64)
        t_turn = np.concatenate([turn, np.zeros(E, dtype=bool)])
        # renumber edge states by head node
        self.state_edge = np.lexsort((f.src, f.dst)).astype(np.int64)   # state -> edge
        self.edge_state = np.empty(E, dtype=np.int64)                    # edge -> state
        self.edge_state[self.state_edge] = np.arange(E)
        remap = np.concatenate([self.edge_state, np.arange(E, E + V)])
        s_f, s_t = remap[e_from], remap[e_to]
        order = np.lexsort((s_t, s_f))
        self.t_from, self.t_to, self.t_turn = s_f[order], s_t[order], t_turn[order]
        self.t_edge = e_to[order]     # the edge driven by a transition (its target state's edge)
        self.indptr = np.searchsorted(self.t_from, np.arange(self.n_states + 1)).astype(np.int32)
        self.indices = self.t_to.astype(np.int32)
        #: node each edge state stands at (ascending)
        self.state_node = f.dst[self.state_edge].astype(np.int64)
        counts = np.bincount(self.state_node, minlength=V)
        if np.any(counts == 0):
            raise ValueError("every node needs an incoming edge")
        self.node_start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.node_count = counts.astype(np.int64)
        # transitions out of the edge states at node v: node_tptr[v] .. + node_tlen[v]
        self.t_count = np.diff(self.indptr).astype(np.int32)
        self.node_tptr = self.indptr[self.node_start].astype(np.int64)
        self.node_tlen = self.indptr[self.node_start + counts].astype(np.int64) - self.node_tptr
        #: node the target state of each transition stands at (targets are edge states)
        self.t_node = self.state_node[self.t_to]
        # the transpose: transition i of the transposed CSR is transition t_perm[i]
        self.t_perm = np.lexsort((self.t_from, self.t_to)).astype(np.int64)
        self.t_indptr = np.searchsorted(self.t_to[self.t_perm],
                                        np.arange(self.n_states + 1)).astype(np.int32)
        self.t_indices = self.t_from[self.t_perm].astype(np.int32)

    def data(self, c: np.ndarray, lam: float) -> np.ndarray:
        """Transition weights for edge weights ``c``."""
        return c[self.t_edge] + lam * self.t_turn

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        """The CSR matrix for transition weights ``data``."""
        return sp.csr_matrix((data, self.indices, self.indptr),
                             shape=(self.n_states, self.n_states))

    def transpose(self, data: np.ndarray) -> sp.csr_matrix:
        """The transposed CSR matrix (edges reversed) for transition weights ``data``."""
        return sp.csr_matrix((data[self.t_perm], self.t_indices, self.t_indptr),
                             shape=(self.n_states, self.n_states))

    def sub_matrix(self, region: np.ndarray, data: np.ndarray, sources: np.ndarray
                   ) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
        """The sub-graph of the states at the nodes of ``region`` plus the start states of
        ``sources``, built directly from the CSR arrays (no scipy fancy indexing).

        Its local states are first the edge states at ``region`` nodes, in global order
        (so grouped by node, ascending), then the start states of ``sources`` in the order
        given, then a sink. Every transition out of a kept state is kept; one into a state
        outside the region points at the sink instead (the sink has no way out, so it is on
        no path between kept states). Every path between kept states of the sub-graph is a path of the full
        graph with the same cost, so distances on it are upper bounds of the true ones.

        Parameters
        ----------
        region : ndarray of bool (V,)
            Nodes kept (the sources must be among them).
        data : ndarray (T,)
            Transition weights of the full graph.
        sources : ndarray of int
            Nodes whose start states are added.

        Returns
        -------
        sub : csr_matrix
        nodes : ndarray of int
            The ``region`` nodes, ascending.
        n_edge_states : ndarray of int, shape (1,)
            Number of local edge states (the start state of ``sources[i]`` is local state
            ``n_edge_states[0] + i``).
        """
        nodes = np.flatnonzero(region)
        cnt = self.node_count[nodes]
        n_e = int(cnt.sum())
        src = np.asarray(sources, dtype=np.int64)
        # edge states at region nodes: contiguous blocks node_start[v] .. + count[v]
        states = _ranges(self.node_start[nodes], cnt, n_e)
        starts = self.n_edges + src
        # local states: region edge states, the sources' start states, one sink; a
        # transition to a state outside the region goes to the sink, which has none out
        # (so it lies on no path to a region state and changes no distance there)
        n_loc = n_e + len(src) + 1
        loc = np.full(self.n_states, n_loc - 1, dtype=np.int32)
        loc[states] = np.arange(n_e, dtype=np.int32)
        loc[starts] = np.arange(n_e, n_loc - 1, dtype=np.int32)
        # transitions out of those states: one contiguous block per node, then per source
        t_lo = np.concatenate([self.node_tptr[nodes], self.indptr[starts]])
        t_ln = np.concatenate([self.node_tlen[nodes],
                               self.indptr[starts + 1] - self.indptr[starts]])
        tr = _ranges(t_lo, t_ln, int(t_ln.sum()))
        indptr = np.zeros(n_loc + 1, dtype=np.int32)
        np.cumsum(self.t_count[states], out=indptr[1:n_e + 1])
        indptr[n_e + 1:n_loc] = indptr[n_e] + np.cumsum(t_ln[len(nodes):])
        indptr[-1] = indptr[-2]
        sub = sp.csr_matrix((data[tr], loc[self.indices[tr]], indptr), shape=(n_loc, n_loc))
        return sub, nodes, np.array([n_e])

    def sub_node_min(self, dist: np.ndarray, nodes: np.ndarray, n_edge_states: int
                     ) -> np.ndarray:
        """J per node (V columns, inf outside ``nodes``) from distances on a sub-graph of
        :meth:`sub_matrix` (rows: sources; start states ignored)."""
        d = np.atleast_2d(dist)[:, :n_edge_states]
        out = np.full((d.shape[0], self.n_nodes), np.inf)
        cnt = self.node_count[nodes]
        if len(nodes):
            out[:, nodes] = np.minimum.reduceat(d, np.cumsum(cnt) - cnt, axis=1)
        return out

    def start_state(self, v: int | np.ndarray) -> int | np.ndarray:
        """The state "at v with no incoming edge"."""
        return self.n_edges + v

    def node_min(self, dist: np.ndarray) -> np.ndarray:
        """Least state distance per node (rows of ``dist``; start states ignored)."""
        d = np.atleast_2d(dist)[:, :self.n_edges]
        return np.minimum.reduceat(d, self.node_start, axis=1)
