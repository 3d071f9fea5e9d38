"""One search spread over the processes of a torch.distributed group: candidate and window parallelism.

``guided_search(..., group=SearchGroup("candidates"))`` (or ``"windows"``) runs the same loop on every process of the
group (launched by ``accelerate launch`` or ``torchrun``; NCCL on GPUs, gloo on CPUs) and gives every process the
result one process would give, bit for bit, when the denoiser is *batch-invariant* (a row's output does not depend
on the other rows of its call; see below).

How the work is split:

* ``"candidates"``: the population's rows (G prompt groups x B candidates) are dealt in contiguous blocks; each
  process makes the model calls of its own candidates only (sampling, resampling, the curvature inversion of a
  prune and of the final ranking). A prune all-gathers the scores (one float per candidate and window) and a 128-bit
  digest per candidate (for the duplicate check), then every process computes the same survivors and only the rows a
  process now owns but did not hold travel, point to point (latents, model output, the scheduler's multistep
  history). The final ranking gathers the scores and each winner is broadcast by its owner. Window-splice
  selection compares every pair of candidates on every overlap, so its prunes gather the population's window
  estimates, latents and outputs.
* ``"windows"``: every process holds the whole population and each model call's rows (windows x candidates) are
  split evenly between the processes and all-gathered before the merge. This is the mode for a population smaller
  than the group (multidiffusion, B = 1) and for the sequential composition's single window at a time.

Randomness: latents are kept at the population's shape on every process, and every random draw (the scheduler's
own noise inside ``step``, resampling, refills, anchors) is made at that shape from the caller's generator(s), as
one process makes it. In candidates mode the rows of other processes' candidates are never computed (they hold
zeros or stale values, and no operation mixes rows before a gather), so the memory that grows with the split --
model activations, the windows' batches -- is per share, while the latent buffers (B latents, a few MB for a
512 x 4608 panorama) are whole. That is what makes a one-generator run reproducible under any split: diffusers'
schedulers draw their noise inside ``step`` at the sample's shape.

Batch invariance: a process evaluates other batches than a single process would (its share of the rows), so the
result is identical only if the denoiser's output for a row does not depend on the rest of the batch. The bundled
demo models are (they evaluate in fixed-size blocks); GPU kernels for real UNets / transformers generally pick their
algorithm by batch size, so there the split changes results at the level of the kernels' rounding (as changing
``max_batch_windows`` does), not in distribution.

A process that fails makes the others fail too, with a clear error and no hang: the launcher (torchrun / accelerate)
stops the group when one process exits with an error, and every collective here turns a broken group into a
``RuntimeError`` that says which collective of which step was lost.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

PARALLEL_MODES = ("candidates", "windows")
_JOINED = False  # whether join_process_group created the default group (leave_process_group destroys only that)


class ProcessGroupBroke(RuntimeError):
    """A collective failed because another process of the group failed or exited (its own error is its launcher's
    to report). The message is one line; the CLI prints it without a traceback."""


def join_process_group(device: str = "cpu") -> tuple[int, int, str]:
    """(rank, world size, device) of this process. Under ``accelerate launch`` or torchrun (``WORLD_SIZE`` > 1 in the
    environment) it joins their process group (NCCL for CUDA, gloo for the CPU) and a ``cuda`` device becomes this
    process's ``cuda:<LOCAL_RANK>``; one process otherwise."""
    import torch.distributed as dist

    global _JOINED
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and dist.is_available() and not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
        _JOINED = True
    if not (dist.is_available() and dist.is_initialized()):
        return 0, 1, device
    if device == "cuda":
        device = f"cuda:{os.environ.get('LOCAL_RANK', '0')}"
    if device.startswith("cuda"):
        torch.cuda.set_device(torch.device(device))  # NCCL's collectives run on the current device
    return dist.get_rank(), dist.get_world_size(), device


def leave_process_group(wait: bool = True) -> None:
    """Leaves the group :func:`join_process_group` created (a caller's own group is left alone). With ``wait`` every
    process first waits for the others: a process that exits while its peers still use the group (process 0
    writing the outputs, say) can take a gloo peer down with SIGABRT. After a failure ``wait=False`` only destroys
    this process's side, as a peer may be gone."""
    import torch.distributed as dist

    global _JOINED
    if not (_JOINED and dist.is_available() and dist.is_initialized()):
        return
    try:
        if wait:
            dist.barrier()
    finally:
        dist.destroy_process_group()
        _JOINED = False


@dataclass
class CommunicationLog:
    """What one process sent and received in a search: per phase ("step", "prune", "final", "setup") the collectives
    made, the payload bytes this process received, and the wall seconds spent in them (waiting for slower processes
    included, so it also measures load imbalance)."""

    calls: dict[str, int] = field(default_factory=dict)
    bytes: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    def add(self, phase: str, nbytes: int, seconds: float) -> None:
        self.calls[phase] = self.calls.get(phase, 0) + 1
        self.bytes[phase] = self.bytes.get(phase, 0) + int(nbytes)
        self.seconds[phase] = self.seconds.get(phase, 0.0) + seconds


def _blocks(n: int, parts: int) -> list[tuple[int, int]]:
    """Contiguous near-equal blocks of ``range(n)``, the first ``n % parts`` one longer (as ``torch.tensor_split``)."""
    base, extra = divmod(n, parts)
    out, start = [], 0
    for p in range(parts):
        stop = start + base + (1 if p < extra else 0)
        out.append((start, stop))
        start = stop
    return out


class SearchGroup:
    """How one search is spread over a torch.distributed process group (see the module docstring).

    Args:
        mode: ``"candidates"`` (each process owns a block of the population) or ``"windows"`` (each model call's
            rows are split; every process holds the whole population).
        process_group: a ``torch.distributed`` group; None for the default (whole-world) group, which must be
            initialised (``torch.distributed.init_process_group``, or :func:`join_process_group` under a launcher).

    Every process of the group must make the same call with the same arguments and the same seeds; the search
    checks that the initial latents agree before any model call.
    """

    def __init__(self, mode: str = "candidates", process_group=None):
        import torch.distributed as dist

        if mode not in PARALLEL_MODES:
            raise ValueError(f"`parallel` must be one of {PARALLEL_MODES} (or None for one process), got {mode!r}.")
        if not (dist.is_available() and dist.is_initialized()):
            raise ValueError(
                f"`parallel={mode!r}` needs an initialised torch.distributed process group: run under "
                "`accelerate launch` or `torchrun` and call `cdgs_gen.join_process_group()` (or "
                "`torch.distributed.init_process_group`) first."
            )
        self.mode = mode
        self.process_group = process_group
        self.rank = dist.get_rank(process_group)
        self.size = dist.get_world_size(process_group)
        self.backend = dist.get_backend(process_group)
        self.log = CommunicationLog()
        self.phase = "setup"  # the search names what it is doing, for the log and for errors
        self.step = -1
        self.device: torch.device | None = None  # the search's latents' device, set by the search

    def __repr__(self) -> str:
        return f"SearchGroup(mode={self.mode!r}, rank={self.rank}, size={self.size}, backend={self.backend!r})"

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    # -- who computes what ---------------------------------------------------------------------------------------
    def check_population(self, num_rows: int) -> None:
        """Candidate parallelism needs a candidate for every process."""
        if self.mode == "candidates" and num_rows < self.size:
            raise ValueError(
                f"`parallel='candidates'` deals the population to {self.size} processes, but it has {num_rows} "
                "candidates (batch x num_candidates); use more candidates, or `parallel='windows'`, which splits the "
                "windows instead."
            )

    def blocks(self, num_rows: int) -> list[tuple[int, int]]:
        """The candidate rows each process owns (candidates mode): contiguous near-equal blocks."""
        return _blocks(num_rows, self.size)

    def owned(self, num_rows: int) -> slice:
        start, stop = self.blocks(num_rows)[self.rank]
        return slice(start, stop)

    def owner(self, num_rows: int) -> torch.LongTensor:
        """`(num_rows,)` the process that owns each candidate row."""
        owner = torch.empty(num_rows, dtype=torch.long)
        for p, (start, stop) in enumerate(self.blocks(num_rows)):
            owner[start:stop] = p
        return owner

    def rows_to_evaluate(self, sample_index: torch.LongTensor, num_candidates: int | None) -> torch.LongTensor:
        """Positions of a model call's rows this process evaluates: its own candidates' rows (candidates mode; rows
        are identified by their candidate, ``sample_index`` < ``num_candidates``), or its even share of the rows."""
        n = sample_index.shape[0]
        if self.mode == "windows" or num_candidates is None:
            start, stop = _blocks(n, self.size)[self.rank]
            return torch.arange(start, stop, device=sample_index.device)
        own = self.owned(num_candidates)
        return torch.nonzero((sample_index >= own.start) & (sample_index < own.stop)).flatten()

    # -- communication -------------------------------------------------------------------------------------------
    def _comm_device(self, tensor: torch.Tensor) -> torch.Tensor:
        return tensor if self.backend == "nccl" else tensor.cpu()

    def _collective(self, what: str, run: Callable[[], object], nbytes: int = 0):
        """Runs one collective, logs it, and turns a broken group (a process failed or exited) into a clear error."""
        start = time.perf_counter()
        try:
            result = run()
        except Exception as error:  # a dead peer surfaces as RuntimeError / DistBackendError / DistNetworkError
            raise ProcessGroupBroke(
                f"CDGS parallel search ({self.mode}, process {self.rank} of {self.size}): the process group broke "
                f"while {what} (phase {self.phase}, step {self.step}); another process failed or exited: its own "
                f"error is reported above by the launcher. ({type(error).__name__}: {error})"
            ) from error
        self.log.add(self.phase, nbytes, time.perf_counter() - start)
        return result

    def _share(self, what: str, tensor: torch.Tensor, rows_by_rank: Sequence[torch.LongTensor]) -> torch.Tensor:
        """Every process sends ``tensor[rows_by_rank[its rank]]`` to all; returns those rows of every process,
        concatenated in rank order (one all-gather of equal-size, zero-padded buffers)."""
        import torch.distributed as dist

        sizes = [len(r) for r in rows_by_rank]
        longest = max(sizes)
        if longest == 0:
            return tensor[:0]
        mine = rows_by_rank[self.rank].to(tensor.device)
        buffer = tensor.new_zeros(longest, *tensor.shape[1:])
        buffer[: sizes[self.rank]] = tensor[mine]
        buffer = self._comm_device(buffer.contiguous())
        gathered = [torch.empty_like(buffer) for _ in range(self.size)]
        nbytes = buffer.element_size() * buffer.numel() * (self.size - 1)
        self._collective(what, lambda: dist.all_gather(gathered, buffer, group=self.process_group), nbytes)
        return torch.cat([g[:s] for g, s in zip(gathered, sizes)]).to(tensor.device)

    def gather_owned(
        self, tensor: torch.Tensor, num_candidates: int, per: int = 1, what: str = "gathering"
    ) -> torch.Tensor:
        """The full tensor, each candidate's ``per`` consecutive rows taken from the process that owns it (candidates
        mode; in windows mode every process already holds every row)."""
        if self.mode == "windows":
            return tensor
        rows = [torch.arange(a * per, b * per) for a, b in self.blocks(num_candidates)]
        return self._share(what, tensor, rows)

    def complete(self, local: torch.Tensor, positions: torch.LongTensor, n: int, what: str) -> torch.Tensor:
        """A model call's `(n, ...)` outputs from this process's ``local`` rows at ``positions``: zeros elsewhere
        (candidates mode: those rows belong to other processes' candidates), or all-gathered (windows mode)."""
        if self.mode == "windows":
            return self._share(what, local, [torch.arange(b - a) for a, b in _blocks(n, self.size)])
        full = local.new_zeros(n, *local.shape[1:])
        full[positions] = local
        return full

    def take(self, tensor: torch.Tensor, index: torch.LongTensor, what: str = "moving survivors") -> torch.Tensor:
        """``tensor[index]`` for the rows this process owns (the population rebuilt from survivors): a survivor held
        by another process comes point to point from it; nothing else moves. Windows mode: ``tensor[index]``."""
        if self.mode == "windows":
            return tensor[index]
        import torch.distributed as dist

        index = index.to("cpu")
        n = index.shape[0]
        owner = self.owner(n)
        out = torch.zeros_like(tensor)
        sends, recvs = [], []
        for p in range(self.size):
            for q in range(self.size):
                rows = [r for r in range(*self.blocks(n)[p]) if int(owner[index[r]]) == q]
                if not rows:
                    continue
                if p == q == self.rank:
                    out[rows] = tensor[index[rows].to(tensor.device)]
                elif q == self.rank:  # I hold these survivors; process p needs them
                    sends.append((p, tensor[index[rows].to(tensor.device)]))
                elif p == self.rank:
                    recvs.append((q, rows))
        if not sends and not recvs:
            return out
        ops, received = [], []
        for p, payload in sends:  # point-to-point peers are named by their global rank
            peer = self._global_rank(p)
            ops.append(dist.P2POp(dist.isend, self._comm_device(payload.contiguous()), peer, self.process_group))
        for q, rows in recvs:
            buffer = self._comm_device(tensor.new_empty(len(rows), *tensor.shape[1:]))
            received.append((rows, buffer))
            ops.append(dist.P2POp(dist.irecv, buffer, self._global_rank(q), self.process_group))
        nbytes = sum(b.element_size() * b.numel() for _, b in received)

        def exchange():
            for request in dist.batch_isend_irecv(ops):
                request.wait()

        self._collective(what, exchange, nbytes)
        for rows, buffer in received:
            out[rows] = buffer.to(tensor.device)
        return out

    def rows_everywhere(self, tensor: torch.Tensor, index: torch.LongTensor, what: str = "gathering the winners"):
        """``tensor[index]`` on every process (candidates mode: each row broadcast by the process that owns it)."""
        if self.mode == "windows":
            return tensor[index]
        import torch.distributed as dist

        index = index.to("cpu")
        owner = self.owner(tensor.shape[0])[index]
        out = tensor[index.to(tensor.device)].clone()  # this process's own rows are right already
        for j in range(index.shape[0]):
            src = int(owner[j])
            buffer = self._comm_device(out[j : j + 1].contiguous())
            nbytes = 0 if src == self.rank else buffer.element_size() * buffer.numel()
            self._collective(
                what, lambda: dist.broadcast(buffer, self._global_rank(src), group=self.process_group), nbytes
            )
            out[j : j + 1] = buffer.to(out.device)
        return out

    def any(self, flag: bool, what: str = "agreeing on an interrupt") -> bool:
        """True on every process when it is True on any (so that all stop at the same step)."""
        import torch.distributed as dist

        value = self._comm_device(torch.tensor([int(bool(flag))], device=self._device()))
        op = dist.ReduceOp.MAX
        self._collective(what, lambda: dist.all_reduce(value, op=op, group=self.process_group), 8)
        return bool(value.item())

    def objects(self, value, what: str) -> list:
        """Every process's ``value`` (a small picklable object), in rank order."""
        import torch.distributed as dist

        out: list = [None] * self.size
        self._collective(what, lambda: dist.all_gather_object(out, value, group=self.process_group), 0)
        return out

    def check_same(self, tensor: torch.Tensor, name: str) -> None:
        """Refuses a call whose ``name`` differs between processes (different seeds or inputs on some process)."""
        from .pruning import row_digest

        digest = row_digest(tensor.reshape(1, -1)).reshape(-1).tolist()
        seen = self.objects(digest, f"comparing `{name}`")
        differ = [p for p, d in enumerate(seen) if d != seen[0]]
        if differ:
            raise ValueError(
                f"`{name}` differs between the processes of the group (process {differ[0]} vs process 0): every "
                "process must make the same call with the same seeds (one generator per candidate, seeded the same)."
            )

    def _global_rank(self, group_rank: int) -> int:
        import torch.distributed as dist

        return group_rank if self.process_group is None else dist.get_global_rank(self.process_group, group_rank)

    def _device(self):
        """Where small control tensors live: the search's device under NCCL (set by the search), else the CPU."""
        if self.backend == "nccl":
            return self.device if self.device is not None else torch.device("cuda", torch.cuda.current_device())
        return torch.device("cpu")
