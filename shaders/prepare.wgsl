// prepare — single-invocation kernels between stages: turn queue counts into indirect dispatch sizes
// and reset the queues the next stage fills, so no count ever travels back to the CPU between bounces.

@group(2) @binding(0) var<storage, read_write> indirect: IndirectArgs;

fn groups(n: u32) -> DispatchArgs {
    return DispatchArgs((n + WG - 1u) / WG, 1u, 1u);
}

@compute @workgroup_size(1)
fn prepare_intersect() {
    let n = atomicLoad(&counts[bounce.parity]);
    indirect.intersect = groups(n);
    atomicStore(&counts[Q_HITS], 0u);
    atomicStore(&counts[Q_MISSES], 0u);
    atomicAdd(&counts[Q_RAYS_TRACED], n);
}

@compute @workgroup_size(1)
fn prepare_shade() {
    indirect.shade = groups(atomicLoad(&counts[Q_HITS]));
    indirect.escaped = groups(atomicLoad(&counts[Q_MISSES]));
    atomicStore(&counts[1u - bounce.parity], 0u);
    atomicStore(&counts[Q_SHADOWS], 0u);
}

@compute @workgroup_size(1)
fn prepare_shadow() {
    let n = atomicLoad(&counts[Q_SHADOWS]);
    indirect.shadow = groups(n);
    atomicAdd(&counts[Q_SHADOWS_TRACED], n);
}
