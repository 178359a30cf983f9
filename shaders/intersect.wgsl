// intersect — closest hit of every ray in this bounce's queue; hits go to the shade queue, misses to
// the escaped queue.

@compute @workgroup_size(64)
fn intersect(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= atomicLoad(&counts[bounce.parity])) {
        return;
    }
    let slot = bounce.parity * params.queue_capacity + gid.x;
    let r = rays[slot];
    let id = path_id(r.path);
    let px = pixels[id.pixel];
    let h = trace(px.frame, r.origin, r.dir, INF, false, alpha_seed(pixel_seed(px), id.sample, r.depth));
    if (h.tri == NONE) {
        misses[atomicAdd(&counts[Q_MISSES], 1u)] = slot;
    } else {
        hits[atomicAdd(&counts[Q_HITS], 1u)] = HitWork(slot, h.tri, h.instance, h.t, h.b1, h.b2, 0u, 0u);
    }
}
