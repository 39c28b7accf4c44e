"""The edit grammar: build a molecule one SELFIES token at a time.

An action is the id of a SELFIES token from a vocabulary learned on the corpus, or STOP
(id 0). Every prefix of actions is a valid molecule, so every intermediate state can be
scored. :class:`GrammarState` is an incremental SELFIES decoder: it mirrors the control
flow of ``selfies.decoder`` (bond-capacity "state", branch budgets, index tokens, rings
formed at the end) token by token, so applying one action costs O(1) work instead of
re-decoding the whole prefix. Tests check it against ``selfies.decoder`` on every prefix of
the default corpus.

Conventions (see the README for the user-facing version):

* Molecules are handled in molDT's canonical form (:func:`dt.chem.canonical_smiles`):
  stereochemistry and isotopes are dropped before encoding, formal charges are kept
  (``[N+1]``, ``[O-1]`` are ordinary atom tokens). Only single-fragment molecules are
  encoded.
* A branch or ring opener and its index tokens leave the molecule unchanged until the
  index is complete: the molecule of a prefix is the decoding of that prefix with any
  trailing, incomplete opener removed.
* The legal-action mask follows the decoder: atoms only from tokens the corpus used as
  atoms; an index token only where SELFIES reads an index, and only tokens the corpus used
  as indices; a branch only where the current atom has more than one free bond (SELFIES
  skips it otherwise and would read the next token as an atom); a ring only where there is
  a free bond and an earlier atom; STOP only on a non-empty molecule. After a start
  fragment (``GrammarState.protected`` atoms), a ring bond may neither start nor end on a
  fragment atom, so edits add to the fragment without changing its bonds or aromaticity.
* Ring closures (learned from the corpus by the dataset builder): ``closure_sizes`` are the
  sizes of the cycle a one-token ring closure makes at the moment it is read (the shortest
  path between its two atoms, plus one) over every encoding of the corpus, and a closure of
  another size is illegal, so the mask never rejects a corpus molecule. This is not the
  corpus's ring sizes (``ring_sizes``: MOSES has rings of 3 to 7 atoms): SELFIES closes a
  fused system's larger cycle first and the next closure shortcuts it (9- and 10-atom
  closure cycles are common in MOSES encodings, 8 rare), so the mask stops macrocycles
  (12+ atoms for MOSES) but not an 8-ring; ``generate.py --filters rings`` rejects compounds
  with a ring size the corpus lacks. Two-token ring indices (closures to atoms 17+ positions
  back) are not limited. A grammar without ``closure_sizes`` (older datasets) limits
  nothing, and ``legal_mask(..., ring_sizes=False)`` lifts the limit for comparisons.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import selfies as sf
from rdkit import Chem
from selfies.grammar_rules import (
    get_index_from_selfies,
    next_atom_state,
    next_branch_state,
    next_ring_state,
    process_atom_symbol,
    process_branch_symbol,
    process_ring_symbol,
)

from dt.chem import canonical_smiles, quiet_rdkit, to_mol

STOP = 0
STOP_TOKEN = "[STOP]"
GRAMMAR_NAME = "selfies-token"

_BOND_TYPES = {1: Chem.BondType.SINGLE, 2: Chem.BondType.DOUBLE, 3: Chem.BondType.TRIPLE}


class GrammarError(ValueError):
    """A molecule the grammar cannot encode, or a vocabulary file that is malformed."""


@dataclass(frozen=True)
class _Token:
    """What the decoder needs to know about one SELFIES symbol."""

    kind: str  # "atom" | "branch" | "ring"
    order: int = 0  # bond order asked for (atom), branch type, or ring bond order
    n_index: int = 0  # index tokens read after a branch / ring opener
    element: str = ""
    capacity: int = 0  # SELFIES bonding capacity of the atom (charge and explicit H applied)
    charge: int = 0
    h_count: int | None = None  # None: organic-subset atom, RDKit adds implicit H
    isotope: int | None = None


def _parse_token(symbol: str) -> _Token | None:
    """Classify a SELFIES symbol; None for symbols the grammar does not support."""
    if symbol[-4:-2] == "ch":
        out = process_branch_symbol(symbol)
        return None if out is None else _Token("branch", order=out[0], n_index=out[1])
    if symbol[-4:-2] == "ng":
        out = process_ring_symbol(symbol)
        if out is None or out[2] != (None, None):  # ring-bond stereo is dropped with stereo
            return None
        return _Token("ring", order=out[0], n_index=out[1])
    out = process_atom_symbol(symbol)
    if out is None:
        return None
    (order, stereo), atom = out
    if atom.chirality is not None or stereo is not None or atom.bonding_capacity <= 0:
        return None
    return _Token(
        "atom",
        order=order,
        element=atom.element,
        capacity=atom.bonding_capacity,
        charge=atom.charge,
        h_count=atom.h_count,
        isotope=atom.isotope,
    )


class _Frame:
    """One derivation level of the SELFIES decoder: the main chain or one branch."""

    __slots__ = ("state", "remaining", "prev")

    def __init__(self, state: int | None, remaining: float, prev: int | None):
        self.state = state  # free bonds of `prev` (0 before the first atom, None = ended)
        self.remaining = remaining  # tokens this level may still consume (inf for main)
        self.prev = prev  # atom new atoms bond to


class GrammarState:
    """A partial molecule under construction, plus the decoder's parse state.

    Create one with :meth:`Grammar.new_state`; :meth:`Grammar.apply` advances it in place.
    """

    __slots__ = (
        "grammar", "actions", "frames", "pending", "atoms", "bonds", "bond_count", "rings",
        "stopped", "protected", "_rw", "_mol", "_smiles",
    )

    def __init__(self, grammar: Grammar | None):
        self.grammar = grammar
        self.actions: list[int] = []  # every action applied, STOP included
        self.frames = [_Frame(0, math.inf, None)]
        self.pending: list | None = None  # [kind, n_index, symbols, payload] while reading an index
        self.atoms: list[_Token] = []
        self.bonds: dict[tuple[int, int], int] = {}  # (i<j) -> order, chain bonds only
        self.bond_count: list[int] = []  # selfies bond counts (chain bonds only)
        self.rings: list[tuple[int, int, int]] = []  # (left atom, right atom, order)
        self.stopped = False
        # Atoms [0, protected) form a start fragment: ring closures may neither start from
        # them (a SELFIES ring onto an existing bond raises its order: benzene + [Ring1][=C]
        # becomes a cumulene ring) nor end on them (a ring bond from a new atom into the
        # fragment can bridge it and change its aromaticity); see Grammar.legal_mask.
        self.protected = 0
        self._rw = Chem.RWMol()
        self._mol: Chem.Mol | None = None
        self._smiles: str | None = ""  # cached canonical SMILES of the current molecule

    # -- what the sampler and the featuriser read -------------------------------------------

    @property
    def num_atoms(self) -> int:
        return len(self.atoms)

    @property
    def done(self) -> bool:
        """True once STOP was taken or the main chain is saturated (later tokens are no-ops)."""
        return self.stopped or (self.frames[0].state is None and self.pending is None)

    @property
    def reading_index(self) -> bool:
        return self.pending is not None

    @property
    def depth(self) -> int:
        """Number of open branches."""
        return len(self.frames) - 1

    @property
    def free_bonds(self) -> int:
        """Free bonds of the atom the next token attaches to (0 if none or the level ended)."""
        return self.frames[-1].state or 0

    def mol(self) -> Chem.Mol | None:
        """The sanitised RDKit molecule of this prefix (None for the empty molecule, or if
        RDKit rejects it, which SELFIES' valence rules should prevent)."""
        if self._mol is None and self.atoms:
            self._mol = self._build_mol()
        return self._mol

    def smiles(self) -> str | None:
        """Canonical SMILES of this prefix ('' when empty, None if RDKit rejects it)."""
        if self._smiles is None:
            mol = self.mol()
            self._smiles = None if mol is None else canonical_smiles(mol)
        return self._smiles

    def share_molecule(self, twin: GrammarState) -> None:
        """Take ``twin``'s built molecule and SMILES: a state with the same actions has the
        same molecule (RDKit Mol objects are not modified once built), so lockstep rollouts
        that reach one prefix build and canonicalise it once."""
        if twin.actions != self.actions:
            raise ValueError("share_molecule needs a state with the same actions")
        self._mol, self._smiles = twin.mol(), twin.smiles()

    def _build_mol(self) -> Chem.Mol | None:
        if not self.rings:
            mol = Chem.Mol(self._rw)
        else:
            mol = Chem.RWMol(self._rw)
            # Mirrors selfies' _form_rings_bilocally: ring bonds are formed after the chain,
            # in order, each limited by the free bonds both ends still have.
            count = list(self.bond_count)
            bonds = self.bonds
            raised: dict[tuple[int, int], int] = {}  # ring-raised orders of existing bonds
            for left, right, order in self.rings:
                if left == right:
                    continue
                lfree = self.atoms[left].capacity - count[left]
                rfree = self.atoms[right].capacity - count[right]
                if lfree <= 0 or rfree <= 0:
                    continue
                order = min(order, lfree, rfree)
                key = (left, right) if left < right else (right, left)
                current = raised.get(key, bonds.get(key))
                if current is not None:
                    new_order = min(order + current, 3)
                    order = new_order - current
                    raised[key] = new_order
                    mol.GetBondBetweenAtoms(*key).SetBondType(_BOND_TYPES[new_order])
                else:
                    raised[key] = order
                    mol.AddBond(key[0], key[1], _BOND_TYPES[order])
                count[left] += order
                count[right] += order
        with quiet_rdkit():
            try:
                Chem.SanitizeMol(mol)
            except Exception:  # RDKit raises a family of sanitisation errors
                return None
        return mol

    # -- the decoder, one token at a time ---------------------------------------------------

    def _consume(self, tok: _Token, symbol: str) -> bool:
        """Advance the parse by one token; returns True if the molecule may have changed."""
        frames = self.frames
        if frames[0].state is None and self.pending is None:
            return False  # main chain saturated: selfies ignores the rest
        for f in frames:  # the token counts against every enclosing branch's budget
            f.remaining -= 1
        changed = False
        if self.pending is not None:
            kind, n_index, symbols, payload = self.pending
            symbols.append(symbol)
            if len(symbols) == n_index:
                self.pending = None
                q = get_index_from_selfies(*symbols)
                if kind == "branch":
                    frames.append(_Frame(payload, q + 1, frames[-1].prev))
                else:
                    right = payload[0]
                    self.rings.append((max(0, right - (q + 1)), right, payload[1]))
                    changed = True
        else:
            top = frames[-1]
            if top.state is None:  # an ended branch consumes the rest of its budget
                pass
            elif tok.kind == "branch":
                if top.state > 1:
                    binit, top.state = next_branch_state(tok.order, top.state)
                    self.pending = ["branch", tok.n_index, [], binit]
            elif tok.kind == "ring":
                if top.state != 0:
                    order, top.state = next_ring_state(tok.order, top.state)
                    self.pending = ["ring", tok.n_index, [], (top.prev, order)]
            else:
                state = top.state
                order, top.state = next_atom_state(tok.order, tok.capacity, state)
                if order > 0 or state == 0:
                    idx = self._add_atom(tok)
                    if order > 0:
                        self._add_bond(top.prev, idx, order)
                    top.prev = idx
                    changed = True
        if self.pending is None:
            while len(frames) > 1 and frames[-1].remaining <= 0:
                frames.pop()
        if changed:
            self._mol = None
            self._smiles = None
        return changed

    def _add_atom(self, tok: _Token) -> int:
        atom = Chem.Atom(tok.element)
        if tok.h_count is not None:  # bracket atom: explicit H count, no implicit H
            atom.SetFormalCharge(tok.charge)
            atom.SetNumExplicitHs(tok.h_count)
            atom.SetNoImplicit(True)
            if tok.isotope is not None:
                atom.SetIsotope(tok.isotope)
        self.atoms.append(tok)
        self.bond_count.append(0)
        return self._rw.AddAtom(atom)

    def _add_bond(self, a: int, b: int, order: int) -> None:
        self._rw.AddBond(a, b, _BOND_TYPES[order])
        self.bonds[(a, b) if a < b else (b, a)] = order
        self.bond_count[a] += order
        self.bond_count[b] += order


class Grammar:
    """The SELFIES-token edit grammar over a vocabulary learned from a corpus.

    ``tokens[i]`` is the SELFIES symbol of action ``i``; ``tokens[0]`` is STOP. Token roles
    (atom / branch / ring / index) are those the corpus used each token in.
    """

    def __init__(self, tokens: Sequence[str], atom: Iterable[str], branch: Iterable[str],
                 ring: Iterable[str], index: Iterable[str], max_length: int = 60,
                 ring_sizes: Iterable[int] | None = None,
                 closure_sizes: Iterable[int] | None = None):
        if not tokens or tokens[0] != STOP_TOKEN:
            raise GrammarError(f"vocabulary must start with {STOP_TOKEN}")
        self.tokens = list(tokens)
        self.token_to_id = {t: i for i, t in enumerate(self.tokens)}
        self.max_length = int(max_length)
        # ring sizes (atoms) the corpus has; None = no limit (see the module docstring)
        self.ring_sizes = None if ring_sizes is None else sorted({int(r) for r in ring_sizes})
        # closure cycle sizes the corpus's encodings make; None = no limit (module docstring)
        self.closure_sizes = (None if closure_sizes is None
                              else sorted({int(r) for r in closure_sizes}))
        self._info: list[_Token | None] = [None]
        for t in self.tokens[1:]:
            info = _parse_token(t)
            if info is None:
                raise GrammarError(f"unsupported SELFIES token in vocabulary: {t}")
            self._info.append(info)
        self.roles = {
            "atom": sorted(set(atom)), "branch": sorted(set(branch)),
            "ring": sorted(set(ring)), "index": sorted(set(index)),
        }
        n = len(self.tokens)
        self._masks = {}
        for role, toks in self.roles.items():
            m = np.zeros(n, dtype=bool)
            for t in toks:
                if t not in self.token_to_id:
                    raise GrammarError(f"role {role!r} names a token not in the vocabulary: {t}")
                m[self.token_to_id[t]] = True
            self._masks[role] = m
        self._stop_only = np.zeros(n, dtype=bool)
        self._stop_only[STOP] = True
        # For start fragments: a ring bond may not end on a protected atom (see legal_mask).
        # The value each token has as a one-token ring index, and the ring openers that read
        # more than one index token (their reach is too long to keep off the fragment).
        self._index_value = np.array([0] + [get_index_from_selfies(t) for t in self.tokens[1:]])
        self._long_ring = np.array([i is not None and i.kind == "ring" and i.n_index > 1
                                    for i in self._info])
        values = self._index_value[self._masks["index"]]
        self._min_index = int(values.min()) if len(values) else None

    @property
    def num_actions(self) -> int:
        return len(self.tokens)

    # -- learning and saving -----------------------------------------------------------------

    @classmethod
    def from_token_sequences(cls, sequences: Iterable[Sequence[str]], max_length: int = 60,
                             ring_sizes: Iterable[int] | None = None) -> Grammar:
        """Learn the vocabulary and token roles from SELFIES token sequences of a corpus
        (``ring_sizes``: the corpus's ring sizes, from :func:`ring_sizes_of`; closure sizes
        are added by the builder once the encodings are replayed)."""
        roles: dict[str, set[str]] = {"atom": set(), "branch": set(), "ring": set(),
                                      "index": set()}
        for symbols in sequences:
            for symbol, role in token_roles(symbols):
                roles[role].add(symbol)
        vocab = sorted(set().union(*roles.values()))
        return cls([STOP_TOKEN, *vocab], max_length=max_length, ring_sizes=ring_sizes, **roles)

    def to_json(self) -> dict:
        out = {"name": GRAMMAR_NAME, "selfies_version": sf.__version__,
               "max_length": self.max_length, "tokens": self.tokens, "roles": self.roles}
        if self.ring_sizes is not None:
            out["ring_sizes"] = self.ring_sizes
        if self.closure_sizes is not None:
            out["closure_sizes"] = self.closure_sizes
        return out

    @classmethod
    def from_json(cls, d: dict) -> Grammar:
        try:
            if d.get("name") != GRAMMAR_NAME:
                raise GrammarError(f"not a {GRAMMAR_NAME} grammar: name={d.get('name')!r}")
            r = d["roles"]
            return cls(d["tokens"], r["atom"], r["branch"], r["ring"], r["index"],
                       max_length=d.get("max_length", 60), ring_sizes=d.get("ring_sizes"),
                       closure_sizes=d.get("closure_sizes"))
        except (KeyError, TypeError, AttributeError) as err:
            raise GrammarError(f"malformed grammar description (missing {err})") from None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> Grammar:
        try:
            return cls.from_json(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError) as err:
            raise GrammarError(f"cannot read grammar file {path}: {err}") from None

    # -- encoding and decoding ---------------------------------------------------------------

    def new_state(self) -> GrammarState:
        return GrammarState(self)

    def apply(self, state: GrammarState, action: int) -> bool:
        """Apply one action to ``state`` in place; returns True if the molecule changed.

        STOP marks the state stopped; any action after STOP raises GrammarError.
        """
        if state.stopped:
            raise GrammarError("action applied after STOP")
        state.actions.append(int(action))
        if action == STOP:
            state.stopped = True
            return False
        return state._consume(self._info[action], self.tokens[action])

    def decode(self, actions: Sequence[int]) -> str | None:
        """Canonical SMILES of an action prefix ('' for the empty molecule); stops at STOP."""
        state = self.new_state()
        for a in actions:
            self.apply(state, a)
            if a == STOP:
                break
        return state.smiles()

    def encode_symbols(self, symbols: Sequence[str]) -> list[int]:
        """Action ids for a SELFIES symbol sequence, STOP appended; GrammarError on OOV."""
        try:
            ids = [self.token_to_id[s] for s in symbols]
        except KeyError as err:
            raise GrammarError(f"token not in vocabulary: {err.args[0]}") from None
        return [*ids, STOP]

    def encode(self, smiles: str, orderings: int = 1, seed: int = 0) -> list[list[int]]:
        """Encode a molecule as up to ``orderings`` distinct action sequences, each ending in
        STOP: the canonical atom order first, then seeded random atom orders.

        Raises GrammarError when the molecule cannot be encoded (parse failure, several
        fragments, an out-of-vocabulary token, too long, or no exact round trip).
        """
        canonical = canonical_smiles(smiles)
        if canonical is None:
            raise GrammarError("unparseable SMILES")
        out = []
        for symbols in selfies_orderings(canonical, orderings, seed):
            if len(symbols) > self.max_length:
                raise GrammarError("too long")
            ids = self.encode_symbols(symbols)
            if self.decode(ids) != canonical:
                raise GrammarError("no exact round trip")
            out.append(ids)
        return out

    # -- legal actions -----------------------------------------------------------------------

    def legal_mask(self, state: GrammarState, ring_sizes: bool = True) -> np.ndarray:
        """Boolean mask [num_actions] of the actions legal in ``state`` (see module doc);
        ``ring_sizes=False`` lifts the corpus's ring-size limit."""
        if state.done:
            return self._stop_only.copy()
        if state.pending is not None:
            mask = self._masks["index"].copy()
            kind, n_index, symbols, payload = state.pending
            if kind == "ring" and state.protected:  # keep the ring bond off the fragment:
                # it would join atom right - (q + 1), so q may be at most right - protected - 1
                mask &= self._index_value <= payload[0] - state.protected - 1
            if kind == "ring" and n_index == 1 and ring_sizes and self.closure_sizes is not None:
                mask &= self._closure_ok(state, payload[0])
            return mask
        top = state.frames[-1]
        mask = self._masks["atom"].copy()  # in an ended branch atoms are harmless fillers
        if top.state is not None:
            if top.state > 1:
                mask |= self._masks["branch"]
            if top.state >= 1 and top.prev is not None and top.prev >= max(1, state.protected):
                if not state.protected:
                    mask |= self._masks["ring"]
                elif (self._min_index is not None
                      and top.prev - state.protected - 1 >= self._min_index):
                    # With a start fragment a ring may close only onto atoms added after it
                    # (a ring bond into the fragment can change its bonds or aromaticity):
                    # one-token indices, limited to those atoms when the index is read.
                    mask |= self._masks["ring"] & ~self._long_ring
        mask[STOP] = state.num_atoms > 0
        if len(state.actions) >= self.max_length:
            mask[:] = False
            mask[STOP] = True
        return mask


    def closure_size(self, state: GrammarState, action: int) -> int | None:
        """The cycle size (atoms) that ``action`` closes if it completes a one-token ring
        index in ``state``: the shortest path between the two atoms, plus one; None when it
        is not such a token, or makes no cycle (the same atom, or an existing bond whose
        order it raises)."""
        if state.pending is None or state.pending[0] != "ring" or state.pending[1] != 1:
            return None
        right = state.pending[3][0]
        dist = _distances(state, right)
        d = dist.get(max(0, right - (int(self._index_value[action]) + 1)))
        return d + 1 if d is not None and d >= 2 else None

    def _closure_ok(self, state: GrammarState, right: int) -> np.ndarray:
        """[num_actions] bool: index tokens whose closure from atom ``right`` makes a cycle
        of a size the corpus's encodings make (or no cycle)."""
        dist = _distances(state, right)
        allowed = set(self.closure_sizes)
        ok = np.ones(self.num_actions, dtype=bool)
        for i in np.flatnonzero(self._masks["index"]):
            d = dist.get(max(0, right - (int(self._index_value[i]) + 1)))
            if d is not None and d >= 2 and d + 1 not in allowed:
                ok[i] = False
        return ok


def _distances(state: GrammarState, source: int) -> dict[int, int]:
    """Breadth-first bond distances from atom ``source`` over chain and earlier ring bonds."""
    adjacency: dict[int, list[int]] = {}
    for a, b in list(state.bonds) + [(x, y) for x, y, _ in state.rings if x != y]:
        adjacency.setdefault(a, []).append(b)
        adjacency.setdefault(b, []).append(a)
    dist, frontier = {source: 0}, [source]
    while frontier:
        nxt = []
        for a in frontier:
            for b in adjacency.get(a, ()):
                if b not in dist:
                    dist[b] = dist[a] + 1
                    nxt.append(b)
        frontier = nxt
    return dist


def ring_sizes_of(smiles: Iterable[str]) -> list[int]:
    """The distinct ring sizes (atoms per SSSR ring) of a corpus's molecules."""
    sizes: set[int] = set()
    with quiet_rdkit():
        for smi in smiles:
            mol = to_mol(smi)
            if mol is not None:
                sizes.update(len(r) for r in mol.GetRingInfo().AtomRings())
    return sorted(sizes)


def token_roles(symbols: Sequence[str]) -> list[tuple[str, str]]:
    """(symbol, role) for each token of a SELFIES sequence as the decoder reads it.

    Roles: "atom", "branch", "ring", "index"; a token the decoder skips gets the role its
    kind would have had. Raises GrammarError for unsupported symbols.
    """
    state = GrammarState(None)  # the parse needs no vocabulary
    out = []
    for s in symbols:
        tok = _parse_token(s)
        if tok is None:
            raise GrammarError(f"unsupported token {s}")
        role = "index" if state.pending is not None else tok.kind
        state._consume(tok, s)
        out.append((s, role))
    return out


def decode_symbols(symbols: Sequence[str]) -> str | None:
    """Canonical SMILES of a SELFIES symbol sequence, decoded by the incremental decoder
    without a vocabulary (None if RDKit rejects it). GrammarError for unsupported symbols."""
    state = GrammarState(None)
    for s in symbols:
        tok = _parse_token(s)
        if tok is None:
            raise GrammarError(f"unsupported token {s}")
        state._consume(tok, s)
    return state.smiles()


def selfies_orderings(canonical: str, orderings: int, seed: int) -> list[list[str]]:
    """Up to ``orderings`` distinct SELFIES symbol lists of one molecule (canonical first).

    Raises GrammarError for several fragments or when SELFIES cannot encode it.
    """
    if "." in canonical:
        raise GrammarError("several fragments")
    mol = to_mol(canonical)
    smiles_list = [canonical]
    if orderings > 1:
        # Seeded random atom orders; a few extra draws because small molecules repeat.
        smiles_list += list(Chem.MolToRandomSmilesVect(mol, 3 * orderings, randomSeed=seed))
    out: list[list[str]] = []
    seen = set()
    for smi in smiles_list:
        kek = to_mol(smi)
        if kek is None:
            continue
        Chem.Kekulize(kek, clearAromaticFlags=True)
        # canonical=False keeps the random atom order of `smi`.
        kek_smiles = Chem.MolToSmiles(kek, kekuleSmiles=True, canonical=False)
        try:
            symbols = list(sf.split_selfies(sf.encoder(kek_smiles)))
        except Exception:  # selfies.EncoderError and parse errors inside selfies
            raise GrammarError("SELFIES cannot encode it") from None
        key = tuple(symbols)
        if key not in seen:
            seen.add(key)
            out.append(symbols)
        if len(out) == orderings:
            break
    return out
