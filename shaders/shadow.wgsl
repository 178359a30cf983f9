// shadow — any-hit test of each next-event ray; unoccluded ones add their contribution to the path.

@compute @workgroup_size(64)
fn shadow(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= atomicLoad(&counts[Q_SHADOWS])) {
        return;
    }
    let s = shadows[gid.x];
    let id = path_id(s.path);
    let px = pixels[id.pixel];
    let seed = alpha_seed(pixel_seed(px), id.sample, s.depth) ^ 0x5bd1e995u;
    let h = trace(px.frame, s.origin, s.dir, s.tmax, true, seed);
    if (h.tri == NONE) {
        paths[s.path].radiance += s.contribution;
    }
}
