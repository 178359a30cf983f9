// prepare — single-invocation kernels between stages: turn queue counts into indirect dispatch sizes
// and reset the queues the next stage fills, so no count ever travels back to the CPU between bounces.

@group(2) @binding(0) var<storage, read_write> indirect: array<u32, 12>;

fn set_groups(at: u32, n: u32) {
    indirect[at] = (n + WG - 1u) / WG;
    indirect[at + 1u] = 1u;
    indirect[at + 2u] = 1u;
}

@compute @workgroup_size(1)
fn prepare_intersect() {
    let n = atomicLoad(&counts[bounce.parity]);
    set_groups(0u, n);
    atomicStore(&counts[Q_HITS], 0u);
    atomicStore(&counts[Q_MISSES], 0u);
    atomicAdd(&counts[Q_RAYS_TRACED], n);
}

@compute @workgroup_size(1)
fn prepare_shade() {
    set_groups(3u, atomicLoad(&counts[Q_HITS]));
    set_groups(6u, atomicLoad(&counts[Q_MISSES]));
    atomicStore(&counts[1u - bounce.parity], 0u);
    atomicStore(&counts[Q_SHADOWS], 0u);
}

@compute @workgroup_size(1)
fn prepare_shadow() {
    let n = atomicLoad(&counts[Q_SHADOWS]);
    set_groups(9u, n);
    atomicAdd(&counts[Q_SHADOWS_TRACED], n);
}
