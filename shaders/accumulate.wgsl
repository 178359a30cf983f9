// accumulate — adds the wave's finished path samples to their pixels, in sample order, so a pixel's sum
// is the same whichever waves or batches carried its samples. Non-finite samples are dropped and counted.

@compute @workgroup_size(64)
fn accumulate(@builtin(global_invocation_id) gid: vec3<u32>) {
    let pixel = params.wave_base / params.spp + gid.x;
    let end = params.wave_base + params.wave_count;
    if (pixel >= params.n_pixels || pixel * params.spp >= end) {
        return;
    }
    let s0 = max(pixel * params.spp, params.wave_base);
    let s1 = min((pixel + 1u) * params.spp, end);
    var acc = accum[pixel];
    for (var g = s0; g < s1; g++) {
        let p = paths[g - params.wave_base];
        let l = p.radiance;
        acc.rays += tally_rays(p.tally);
        if ((p.tally & TALLY_INVALID) == 0u && is_finite3(l)) {
            acc.sum += l;
            acc.count += 1u;
        } else {
            atomicAdd(&counts[Q_NONFINITE], 1u);
        }
    }
    accum[pixel] = acc;
}
