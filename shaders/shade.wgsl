// shade — at each surface hit: emission (MIS-weighted against light sampling), a next-event light
// sample pushed to the shadow queue, a BSDF sample with Russian roulette pushed to the next ray queue.

struct Surface {
    p: vec3<f32>,
    // Unit geometric normal (front = counter-clockwise, mirrored transforms accounted for).
    ng: vec3<f32>,
    // Unit shading normal (interpolated NORMAL, or ng without normals). Emission leaves its side only.
    ns: vec3<f32>,
    uv: vec2<f32>,
    area: f32,
}

fn surface_at(tri: u32, inst: Instance, b1: f32, b2: f32) -> Surface {
    let t = tris[tri];
    let ti = tri_info[tri];
    let va = vertices[ti.v[0]];
    let vb = vertices[ti.v[1]];
    let vc = vertices[ti.v[2]];
    let b0 = 1.0 - b1 - b2;
    var p = t.v0 + b1 * t.e1 + b2 * t.e2;
    var ng = cross(t.e1, t.e2);
    var ns = va.n * b0 + vb.n * b1 + vc.n * b2;
    var e1 = t.e1;
    var e2 = t.e2;
    if (inst.identity == 0u) {
        p = xform_point(inst.world_from_object, p);
        ng = xform_normal(inst.object_from_world, ng);
        ns = xform_normal(inst.object_from_world, ns);
        e1 = xform_vector(inst.world_from_object, e1);
        e2 = xform_vector(inst.world_from_object, e2);
    }
    let area = 0.5 * length(cross(e1, e2));
    ng = normalize(ng);
    if (dot(ns, ns) > 0.0) {
        ns = normalize(ns);
    } else {
        ns = ng;
    }
    let uv = vec2<f32>(va.u, va.v) * b0 + vec2<f32>(vb.u, vb.v) * b1 + vec2<f32>(vc.u, vc.v) * b2;
    return Surface(p, ng, ns, uv, area);
}

fn emitted(m: Material, uv: vec2<f32>) -> vec3<f32> {
    var e = m.emissive;
    if (m.emissive_tex.image != NONE) {
        e *= sample_texture(m.emissive_tex, uv, 0u, 0.0).rgb;
    }
    return e;
}

// a² / (a² + b²) for the pdfs a (the strategy taken) and b, computed from their ratio: the squares of a
// grazing-angle pdf (1e20 and more) overflow to inf and the quotient to NaN, which dropped the sample.
fn power_heuristic(a: f32, b: f32) -> f32 {
    if (!(a > 0.0)) {
        return 0.0;
    }
    if (!(b > 0.0)) {
        return 1.0;
    }
    if (a == b) {
        return 0.5; // also both infinite
    }
    if (a > b) {
        let r = b / a;
        return 1.0 / (1.0 + r * r);
    }
    let r = a / b;
    let r2 = r * r;
    return r2 / (1.0 + r2);
}

// ---- BSDF: two-sided Lambert, or glTF metallic-roughness (Lambert + GGX, Smith height-correlated) ----

struct Bsdf {
    diffuse: vec3<f32>,
    f0: vec3<f32>,
    alpha: f32,
    p_spec: f32,
}

struct BsdfSample {
    wi: vec3<f32>,
    f: vec3<f32>,
    pdf: f32,
}

fn make_bsdf(m: Material, uv: vec2<f32>, n: vec3<f32>, wo: vec3<f32>) -> Bsdf {
    var base = m.base_color.rgb;
    if (m.base_tex.image != NONE) {
        base *= sample_texture(m.base_tex, uv, 0u, 0.0).rgb;
    }
    if (params.lambert != 0u) {
        return Bsdf(base, vec3<f32>(0.0), 1.0, 0.0);
    }
    var metallic = m.metallic;
    var roughness = m.roughness;
    if (m.mr_tex.image != NONE) {
        let t = sample_texture(m.mr_tex, uv, 1u, 0.0);
        roughness *= t.g;
        metallic *= t.b;
    }
    let f0 = mix(vec3<f32>(0.04), base, metallic);
    let diffuse = base * (1.0 - metallic);
    let r = clamp(roughness, 0.0, 1.0);
    let alpha = max(r * r, 0.002);
    let s = luminance(fresnel(f0, max(dot(n, wo), 0.0)));
    let d = luminance(diffuse) * (1.0 - s);
    var p_spec = 1.0;
    if (d > 0.0) {
        p_spec = clamp(s / (s + d), 0.05, 0.95);
    }
    return Bsdf(diffuse, f0, alpha, p_spec);
}

fn fresnel(f0: vec3<f32>, c: f32) -> vec3<f32> {
    let k = 1.0 - c;
    let k2 = k * k;
    return f0 + (vec3<f32>(1.0) - f0) * (k2 * k2 * k);
}

fn ggx_d(a2: f32, noh: f32) -> f32 {
    let t = noh * noh * (a2 - 1.0) + 1.0;
    return a2 / (PI * t * t);
}

fn smith_lambda(a2: f32, c: f32) -> f32 {
    let c2 = c * c;
    return 0.5 * (-1.0 + sqrt(1.0 + a2 * max(1.0 - c2, 0.0) / max(c2, 1e-12)));
}

// f (rgb) and solid-angle pdf (w) for wo, wi on the side of n (n already faces wo).
fn eval_bsdf(b: Bsdf, n: vec3<f32>, wo: vec3<f32>, wi: vec3<f32>) -> vec4<f32> {
    let nol = dot(n, wi);
    let nov = dot(n, wo);
    if (nol <= 0.0 || nov <= 0.0) {
        return vec4<f32>(0.0);
    }
    if (b.p_spec == 0.0) {
        return vec4<f32>(b.diffuse * INV_PI, nol * INV_PI);
    }
    let h = normalize(wo + wi);
    let noh = max(dot(n, h), 0.0);
    let voh = max(dot(wo, h), 0.0);
    let a2 = b.alpha * b.alpha;
    let fr = fresnel(b.f0, voh);
    let d = ggx_d(a2, noh);
    let lo = smith_lambda(a2, nov);
    let li = smith_lambda(a2, nol);
    let spec = fr * d / (4.0 * nol * nov * (1.0 + lo + li));
    let f = (vec3<f32>(1.0) - fr) * b.diffuse * INV_PI + spec;
    let pdf_spec = d / (4.0 * nov * (1.0 + lo));
    let pdf = b.p_spec * pdf_spec + (1.0 - b.p_spec) * nol * INV_PI;
    return vec4<f32>(f, pdf);
}

fn concentric_disk(u: vec2<f32>) -> vec2<f32> {
    let o = 2.0 * u - vec2<f32>(1.0);
    if (o.x == 0.0 && o.y == 0.0) {
        return vec2<f32>(0.0);
    }
    var r: f32;
    var theta: f32;
    if (abs(o.x) > abs(o.y)) {
        r = o.x;
        theta = (PI / 4.0) * (o.y / o.x);
    } else {
        r = o.y;
        theta = PI / 2.0 - (PI / 4.0) * (o.x / o.y);
    }
    return r * vec2<f32>(cos(theta), sin(theta));
}

fn sample_bsdf(b: Bsdf, n: vec3<f32>, wo: vec3<f32>, u: vec3<f32>) -> BsdfSample {
    let frame = basis(n);
    var wi: vec3<f32>;
    if (u.z >= b.p_spec) {
        let d = concentric_disk(u.xy);
        wi = frame * vec3<f32>(d, sqrt(max(0.0, 1.0 - dot(d, d))));
    } else {
        // Visible-normal sampling with spherical caps (Dupuy & Benyoub 2023).
        let wl = transpose(frame) * wo;
        let v = normalize(vec3<f32>(b.alpha * wl.x, b.alpha * wl.y, wl.z));
        let phi = 2.0 * PI * u.x;
        let z = (1.0 - u.y) * (1.0 + v.z) - v.z;
        let st = sqrt(clamp(1.0 - z * z, 0.0, 1.0));
        let hc = vec3<f32>(st * cos(phi), st * sin(phi), z) + v;
        let hl = normalize(vec3<f32>(b.alpha * hc.x, b.alpha * hc.y, max(hc.z, 1e-6)));
        let h = frame * hl;
        wi = reflect(-wo, h);
    }
    let e = eval_bsdf(b, n, wo, wi);
    return BsdfSample(wi, e.xyz, e.w);
}

// ---- light sampling ----

struct LightSample {
    wi: vec3<f32>,
    // Radiance (area lights) or irradiance-like term (punctual), already divided by the pdf.
    weight: vec3<f32>,
    // Solid-angle pdf for MIS; 0 for delta lights.
    pdf: f32,
    tmax: f32,
    origin_target: vec3<f32>,
}

// Alias-table pick: the bin from all 32 bits of `bin_bits` (floor(bits·n / 2^32), exact, so every bin is
// equally likely to within n / 2^32 for any n), the coin from its own dimension. (Reusing the fraction
// of a 24-bit u·n left 24 − log2(n) bits for the coin: from ~10⁴ lights the pick probability was no
// longer the stored pmf, and NEE was biased.)
fn pick_light(bin_bits: u32, coin: f32) -> vec2<f32> {
    let n = params.n_lights;
    let i = min(mul_hi(bin_bits, n), n - 1u);
    let e = alias_table[i];
    let chosen = select(e.alias_index, i, coin < e.q);
    return vec2<f32>(bitcast<f32>(chosen), alias_table[chosen].pmf);
}

// Samples a light for the point p (frame-local frame index `frame`) with the light group's four
// dimensions: x picks the light (as bits), y and z place the point, w is the alias coin.
// weight = 0 when nothing to add.
fn sample_light(frame: u32, p: vec3<f32>, ub: vec4<u32>) -> LightSample {
    var out = LightSample(vec3<f32>(0.0, 0.0, 1.0), vec3<f32>(0.0), 0.0, 0.0, p);
    let u = to_unit(ub);
    let pick = pick_light(ub.x, u.w);
    let li = bitcast<u32>(pick.x);
    let pmf = pick.y;
    let l = lights[li];
    if (l.kind == LIGHT_TRIANGLE) {
        let inst = instances[frame * params.n_instances + l.instance];
        let su = sqrt(u.y);
        let b1 = su * (1.0 - u.z);
        let b2 = su * u.z;
        let s = surface_at(l.index, inst, b1, b2);
        let to = s.p - p;
        let dist2 = dot(to, to);
        if (dist2 <= 0.0) {
            return out;
        }
        let dist = sqrt(dist2);
        let wi = to / dist;
        if (dot(-wi, s.ns) <= 0.0) {
            return out; // the sampled point shows us its back
        }
        let cos_l = abs(dot(wi, s.ng));
        let pdf = pmf * dist2 / max(cos_l * s.area, 1e-30);
        let m = materials[tri_info[l.index].material];
        out.wi = wi;
        out.pdf = pdf;
        // A BSDF ray sees a masked or blended emitter only where the stochastic alpha test keeps it
        // (probability = opacity): light sampling weights its emission by the same opacity.
        out.weight = emitted(m, s.uv) * opacity(m, s.uv) / pdf;
        // Aim at a point lifted off the light toward us, so the shadow ray stops short of the emitter.
        out.origin_target = offset_ray(s.p, select(-s.ng, s.ng, dot(s.ng, wi) < 0.0));
        out.tmax = 1.0;
        return out;
    }
    let pl = punctual[frame * params.n_punctual + l.index];
    if (l.kind == LIGHT_POINT) {
        let to = pl.pos_or_dir.xyz - p;
        let dist2 = dot(to, to);
        if (dist2 <= 0.0) {
            return out;
        }
        out.wi = to * inverseSqrt(dist2);
        out.weight = pl.value.xyz / (dist2 * pmf);
        out.origin_target = pl.pos_or_dir.xyz;
        out.tmax = 1.0;
        return out;
    }
    out.wi = -pl.pos_or_dir.xyz;
    out.weight = pl.value.xyz / pmf;
    out.tmax = INF;
    return out;
}

fn light_pdf_of_hit(tri: u32, inst: Instance, s: Surface, wo: vec3<f32>, t: f32) -> f32 {
    let rank = tri_light[tri];
    if (rank == NONE || params.n_lights == 0u) {
        return 0.0;
    }
    let pmf = alias_table[inst.light_base + rank].pmf;
    let cos_l = abs(dot(wo, s.ng));
    return pmf * t * t / max(cos_l * s.area, 1e-30);
}

@compute @workgroup_size(64)
fn shade(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= atomicLoad(&counts[Q_HITS])) {
        return;
    }
    let hit = hits[gid.x];
    let ray = rays[hit.ray];
    var path = paths[ray.path];
    let id = path_id(ray.path);
    let px = pixels[id.pixel];
    let seed = pixel_seed(px);
    let inst = instances[px.frame * params.n_instances + hit.instance];
    let s = surface_at(hit.tri, inst, hit.b1, hit.b2);
    let m = materials[tri_info[hit.tri].material];
    let wo = -ray.dir;

    // Emission, front side only.
    if (any(m.emissive > vec3<f32>(0.0)) && dot(wo, s.ns) > 0.0) {
        var w = 1.0;
        if (ray.depth > 1u) {
            w = power_heuristic(path.bsdf_pdf, light_pdf_of_hit(hit.tri, inst, s, wo, hit.t));
        }
        path.radiance += path.throughput * emitted(m, s.uv) * w;
    }
    if (ray.depth >= params.max_depth) {
        paths[ray.path] = path;
        return;
    }

    // Two-sided shading: both normals turned toward the viewer.
    let ns = select(s.ns, -s.ns, dot(s.ns, wo) < 0.0);
    let ng = select(s.ng, -s.ng, dot(s.ng, wo) < 0.0);
    let bsdf = make_bsdf(m, s.uv, ns, wo);
    let vertex = ray.depth;

    // Next-event estimation.
    if (params.n_lights > 0u) {
        let ul = sample4_bits(seed, light_group(vertex), id.sample);
        let ls = sample_light(px.frame, s.p, ul);
        if (any(ls.weight > vec3<f32>(0.0))) {
            let e = eval_bsdf(bsdf, ns, wo, ls.wi);
            var w = 1.0;
            if (ls.pdf > 0.0) {
                w = power_heuristic(ls.pdf, e.w);
            }
            let c = path.throughput * e.xyz * dot(ns, ls.wi) * ls.weight * w;
            if (any(c > vec3<f32>(0.0))) {
                let o = offset_ray(s.p, select(-ng, ng, dot(ng, ls.wi) > 0.0));
                var d = ls.wi;
                var tmax = INF;
                if (ls.tmax != INF) {
                    let to = ls.origin_target - o;
                    tmax = length(to);
                    d = to / tmax;
                }
                shadows[atomicAdd(&counts[Q_SHADOWS], 1u)] = ShadowWork(o, ray.path, d, tmax, c, vertex);
                path.tally += TALLY_SHADOW;
            }
        }
    }

    // Continue the path.
    let ub = sample4(seed, bsdf_group(vertex), id.sample);
    let bs = sample_bsdf(bsdf, ns, wo, ub.xyz);
    if (bs.pdf <= 0.0 || all(bs.f == vec3<f32>(0.0))) {
        paths[ray.path] = path;
        return;
    }
    var throughput = path.throughput * bs.f * (dot(ns, bs.wi) / bs.pdf);
    if (vertex >= RR_DEPTH) {
        let q = min(max(throughput.x, max(throughput.y, throughput.z)), 0.95);
        if (ub.w >= q) {
            paths[ray.path] = path;
            return;
        }
        throughput /= q;
    }
    if (!is_finite3(throughput)) {
        path.tally |= TALLY_INVALID;
        paths[ray.path] = path;
        return;
    }
    path.throughput = throughput;
    path.bsdf_pdf = bs.pdf;
    path.tally += TALLY_RAY;
    paths[ray.path] = path;
    let o = offset_ray(s.p, select(-ng, ng, dot(ng, bs.wi) > 0.0));
    let out_slot = (1u - bounce.parity) * params.queue_capacity + atomicAdd(&counts[1u - bounce.parity], 1u);
    rays[out_slot] = RayWork(o, ray.path, bs.wi, ray.depth + 1u);
}
