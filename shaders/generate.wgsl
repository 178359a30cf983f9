// generate — one camera ray per path of the wave: path g of the batch is sample
// first_sample + g % spp of pixel g / spp, so its value cannot depend on how the batch was cut.

@compute @workgroup_size(64)
fn generate(@builtin(global_invocation_id) gid: vec3<u32>) {
    let path = gid.x;
    if (path == 0u) {
        atomicStore(&counts[0], params.wave_count);
    }
    if (path >= params.wave_count) {
        return;
    }
    let id = path_id(path);
    let px = pixels[id.pixel];
    let u = sample4(pixel_seed(px), 0u, id.sample);
    let cam = cameras[px.frame];
    let film = vec2<f32>(f32(px.x) + u.x, f32(px.y) + u.y) / vec2<f32>(f32(params.width), f32(params.height));
    let ndc = vec2<f32>(2.0 * film.x - 1.0, 1.0 - 2.0 * film.y);
    var o = cam.origin.xyz;
    var d = cam.forward.xyz;
    if (cam.origin.w == 0.0) {
        d = normalize(ndc.x * cam.right.xyz + ndc.y * cam.up.xyz + cam.forward.xyz);
        o += params.extent.x * d;
    } else {
        o += ndc.x * cam.right.xyz + ndc.y * cam.up.xyz;
    }
    paths[path] = PathState(vec3<f32>(0.0), 0.0, vec3<f32>(1.0), TALLY_RAY);
    rays[path] = RayWork(o, path, d, 1u);
}
