"""Every block sum of the solver: tile reductions over blocks of REDUCTION_BLOCK entries in a
fixed order, so every total is deterministic (no atomics). A value array is summed in two
passes: ``block_sums`` writes one partial per block, then :func:`total_of` (or
:func:`sum_of_blocks`) adds the partials block by block inside the kernel that needs the total."""

import warp as wp

from frepd.precision import scalar_types

T = scalar_types(__name__)
Real = T.Real

REDUCTION_BLOCK = 256  # entries per block of the tile reductions


@wp.kernel
def block_sums(values: wp.array(dtype=Real), out_offset: int, out: wp.array(dtype=Real)):
    """out[offset + b] = sum of block b of ``values`` (REDUCTION_BLOCK entries, zero-padded),
    summed by a tile reduction: a fixed order, so the result is deterministic."""
    b, lane = wp.tid()
    tile = wp.tile_load(values, shape=REDUCTION_BLOCK, offset=b * REDUCTION_BLOCK)
    wp.tile_store(out, wp.tile_sum(tile), offset=out_offset + b)


@wp.kernel
def block_sums_pair(
    a: wp.array(dtype=Real), b_values: wp.array(dtype=Real), a_offset: int,
    a_out: wp.array(dtype=Real), b_out: wp.array(dtype=Real),
):
    """block_sums of two arrays of the same length in one launch."""
    b, lane = wp.tid()
    ta = wp.tile_load(a, shape=REDUCTION_BLOCK, offset=b * REDUCTION_BLOCK)
    tb = wp.tile_load(b_values, shape=REDUCTION_BLOCK, offset=b * REDUCTION_BLOCK)
    wp.tile_store(a_out, wp.tile_sum(ta), offset=a_offset + b)
    wp.tile_store(b_out, wp.tile_sum(tb), offset=b)


@wp.kernel
def column_sums(values: wp.array(dtype=Real), blocks_per_column: int, column_stride: int,
                out: wp.array(dtype=Real)):
    """Block partials of each column of ``values`` (blocks_per_column blocks of REDUCTION_BLOCK
    entries): column c sums block by block into out[c·column_stride + b]. Entries past
    blocks_per_column stay zero."""
    b, lane = wp.tid()
    c = b // blocks_per_column
    tile = wp.tile_load(values, shape=REDUCTION_BLOCK, offset=b * REDUCTION_BLOCK)
    wp.tile_store(out, wp.tile_sum(tile), offset=c * column_stride + b - c * blocks_per_column)


@wp.func
def sum_of_blocks(partials: wp.array(dtype=Real), offset: int, blocks: int):
    """Sum of ``blocks`` blocks of ``partials`` from ``offset``, block by block in a fixed order
    (a 1-entry tile)."""
    acc = wp.tile_zeros(shape=1, dtype=Real)
    for k in range(blocks):
        acc += wp.tile_sum(wp.tile_load(partials, shape=REDUCTION_BLOCK, offset=offset + k * REDUCTION_BLOCK))
    return acc


@wp.func
def total_of(partials: wp.array(dtype=Real)):
    """Sum of all block partials (a 1-entry tile; the last block zero-padded)."""
    return sum_of_blocks(partials, 0, (partials.shape[0] + REDUCTION_BLOCK - 1) // REDUCTION_BLOCK)


@wp.kernel
def energy_total(energy_partials: wp.array(dtype=Real), slot: int, sched: wp.array(dtype=Real)):
    """sched[slot] = the objective from its block partials (fixed order, as in the check)."""
    block, lane = wp.tid()
    e_tile = total_of(energy_partials)
    if lane == 0:
        sched[slot] = e_tile[0]
