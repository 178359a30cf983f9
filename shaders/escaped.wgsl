// escaped — rays that left the scene see the uniform environment. The environment is not light-sampled,
// so BSDF sampling is its only strategy and needs no MIS weight.

@compute @workgroup_size(64)
fn escaped(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= atomicLoad(&counts[Q_MISSES])) {
        return;
    }
    let p = rays[misses[gid.x]].path;
    paths[p].radiance += paths[p].throughput * params.env.xyz;
}
