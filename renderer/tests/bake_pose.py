#!/usr/bin/env python3
"""Bakes one pose of a skinned (or morphed) glTF binary into a static glTF: an implementation of the
glTF 2.0 animation, morph target and skinning rules independent of the renderer's (another language,
no shared code, the standard library only), which tests/deform_render.rs renders against the
renderer's own deformation of the same frame.

    bake_pose.py IN.glb ANIMATION TIME OUT.gltf

ANIMATION is a name or an index. OUT.gltf holds one node without a transform and the file's meshes
deformed at TIME (seconds) in world space, with their UVs, materials and images.
"""

import base64
import json
import math
import struct
import sys

COMPONENT = {5120: ("b", 1), 5121: ("B", 1), 5122: ("h", 2), 5123: ("H", 2), 5125: ("I", 4), 5126: ("f", 4)}
WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
NORM = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}


def read_glb(path):
    data = open(path, "rb").read()
    if data[:4] != b"glTF":
        sys.exit(f"{path}: not a glTF binary")
    n = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + n])
    off = 20 + n
    binary = b""
    if off < len(data):
        m = struct.unpack_from("<I", data, off)[0]
        binary = data[off + 8 : off + 8 + m]
    return doc, binary


def accessor(doc, binary, i):
    a = doc["accessors"][i]
    if "sparse" in a:
        sys.exit("sparse accessors are not supported by this script")
    fmt, size = COMPONENT[a["componentType"]]
    w = WIDTH[a["type"]]
    v = doc["bufferViews"][a["bufferView"]]
    stride = v.get("byteStride", size * w)
    base = v.get("byteOffset", 0) + a.get("byteOffset", 0)
    out = []
    for k in range(a["count"]):
        e = list(struct.unpack_from("<" + fmt * w, binary, base + k * stride))
        if a.get("normalized") and a["componentType"] in NORM:
            e = [max(x / NORM[a["componentType"]], -1.0) for x in e]
        out.append(e)
    return out


# 4x4 matrices as 16 floats, column-major (glTF's order): m[c * 4 + r].
def mul(a, b):
    return [sum(a[k * 4 + r] * b[c * 4 + k] for k in range(4)) for c in range(4) for r in range(4)]


def trs(t, q, s):
    x, y, z, w = q
    r = [
        1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w), 0,
        2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w), 0,
        2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y), 0,
        0, 0, 0, 1,
    ]
    for c in range(3):
        for k in range(3):
            r[c * 4 + k] *= s[c]
    r[12], r[13], r[14] = t
    return r


def point(m, p):
    return [m[r] * p[0] + m[4 + r] * p[1] + m[8 + r] * p[2] + m[12 + r] for r in range(3)]


def normal_matrix(m):
    """The cofactor matrix of m's upper 3x3 times the sign of its determinant: the inverse transpose up
    to a positive scale (normals are normalised by whoever reads them), as rows."""
    a = [[m[c * 4 + r] for c in range(3)] for r in range(3)]
    cof = [[a[(r + 1) % 3][(c + 1) % 3] * a[(r + 2) % 3][(c + 2) % 3]
            - a[(r + 1) % 3][(c + 2) % 3] * a[(r + 2) % 3][(c + 1) % 3] for c in range(3)] for r in range(3)]
    det = sum(a[0][c] * cof[0][c] for c in range(3))
    sign = -1.0 if det < 0 else 1.0
    return [[sign * x for x in row] for row in cof]


def apply(rows, v):
    return [sum(rows[r][c] * v[c] for c in range(3)) for r in range(3)]


def normalize(q):
    n = math.sqrt(sum(c * c for c in q)) or 1.0
    return [c / n for c in q]


def slerp(a, b, u):
    d = sum(x * y for x, y in zip(a, b))
    if d < 0:
        b, d = [-c for c in b], -d
    if d > 0.9995:
        return normalize([x + (y - x) * u for x, y in zip(a, b)])
    th = math.acos(min(d, 1.0))
    s = math.sin(th)
    return [x * math.sin((1 - u) * th) / s + y * math.sin(u * th) / s for x, y in zip(a, b)]


def sample(times, values, interp, t, rotation):
    cubic = interp == "CUBICSPLINE"
    val = (lambda i: values[3 * i + 1]) if cubic else (lambda i: values[i])
    if len(times) == 1 or t <= times[0]:
        out = val(0)
    elif t >= times[-1]:
        out = val(len(times) - 1)
    else:
        j = max(i for i in range(len(times)) if times[i] <= t)
        dt = times[j + 1] - times[j]
        u = (t - times[j]) / dt if dt > 0 else 0.0
        if interp == "STEP":
            out = val(j)
        elif cubic:
            u2, u3 = u * u, u * u * u
            p0, m0, p1, m1 = val(j), values[3 * j + 2], val(j + 1), values[3 * (j + 1)]
            out = [
                p0[c] * (2 * u3 - 3 * u2 + 1) + m0[c] * dt * (u3 - 2 * u2 + u)
                + p1[c] * (-2 * u3 + 3 * u2) + m1[c] * dt * (u3 - u2)
                for c in range(len(p0))
            ]
        elif rotation:
            out = slerp(normalize(val(j)), normalize(val(j + 1)), u)
        else:
            out = [x + (y - x) * u for x, y in zip(val(j), val(j + 1))]
    return normalize(out) if rotation else out


def main():
    src, which, t, dst = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
    doc, binary = read_glb(src)
    nodes = doc["nodes"]
    anims = doc.get("animations", [])
    names = [a.get("name") for a in anims]
    anim = anims[names.index(which)] if which in names else anims[int(which)]
    local = [dict(t=n.get("translation", [0, 0, 0]), r=n.get("rotation", [0, 0, 0, 1]),
                  s=n.get("scale", [1, 1, 1]), w=n.get("weights")) for n in nodes]
    for ch in anim["channels"]:
        smp = anim["samplers"][ch["sampler"]]
        times = [x[0] for x in accessor(doc, binary, smp["input"])]
        vals = accessor(doc, binary, smp["output"])
        node, path = ch["target"]["node"], ch["target"]["path"]
        interp = smp.get("interpolation", "LINEAR")
        if path == "weights":
            per = len(vals) // (len(times) * (3 if interp == "CUBICSPLINE" else 1))
            flat = [v[0] for v in vals]
            vals = [flat[i * per : (i + 1) * per] for i in range(len(flat) // per)]
            local[node]["w"] = sample(times, vals, interp, t, False)
        else:
            key = {"translation": "t", "rotation": "r", "scale": "s"}[path]
            local[node][key] = sample(times, vals, interp, t, path == "rotation")
    world = [None] * len(nodes)
    scene = doc["scenes"][doc.get("scene", 0)]
    stack = [(r, None) for r in scene["nodes"]]
    while stack:
        n, parent = stack.pop()
        m = nodes[n]["matrix"] if "matrix" in nodes[n] else trs(local[n]["t"], local[n]["r"], local[n]["s"])
        world[n] = m if parent is None else mul(world[parent], m)
        stack += [(c, n) for c in nodes[n].get("children", [])]

    out_buf = bytearray()
    out = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [],
           "meshes": [], "accessors": [], "bufferViews": [],
           "materials": doc.get("materials", []), "textures": doc.get("textures", []),
           "samplers": doc.get("samplers", []), "images": []}
    for img in doc.get("images", []):
        v = doc["bufferViews"][img["bufferView"]]
        o = v.get("byteOffset", 0)
        b64 = base64.b64encode(binary[o : o + v["byteLength"]]).decode()
        out["images"].append({"uri": f"data:{img['mimeType']};base64,{b64}"})

    def put(rows, fmt, ty, comp):
        while len(out_buf) % 4:
            out_buf.append(0)
        start = len(out_buf)
        for r in rows:
            out_buf.extend(struct.pack("<" + fmt * len(r), *r))
        out["bufferViews"].append({"buffer": 0, "byteOffset": start, "byteLength": len(out_buf) - start})
        a = {"bufferView": len(out["bufferViews"]) - 1, "componentType": comp, "count": len(rows), "type": ty}
        if ty == "VEC3":
            a["min"] = [min(r[c] for r in rows) for c in range(3)]
            a["max"] = [max(r[c] for r in rows) for c in range(3)]
        out["accessors"].append(a)
        return len(out["accessors"]) - 1

    children = []
    for n, node in enumerate(nodes):
        if "mesh" not in node or world[n] is None:
            continue
        mesh = doc["meshes"][node["mesh"]]
        weights = local[n]["w"] or mesh.get("weights") or []
        prims = []
        for p in mesh["primitives"]:
            at = p["attributes"]
            pos = accessor(doc, binary, at["POSITION"])
            nor = accessor(doc, binary, at["NORMAL"]) if "NORMAL" in at else None
            for k, tgt in enumerate(p.get("targets", [])):
                w = weights[k] if k < len(weights) else 0.0
                for key, arr in (("POSITION", pos), ("NORMAL", nor)):
                    if key in tgt and arr is not None and w:
                        d = accessor(doc, binary, tgt[key])
                        for i in range(len(arr)):
                            arr[i] = [arr[i][c] + w * d[i][c] for c in range(3)]
            if "skin" in node:
                skin = doc["skins"][node["skin"]]
                ibm = accessor(doc, binary, skin["inverseBindMatrices"]) if "inverseBindMatrices" in skin \
                    else [trs([0, 0, 0], [0, 0, 0, 1], [1, 1, 1])] * len(skin["joints"])
                jm = [mul(world[j], ibm[k]) for k, j in enumerate(skin["joints"])]
                joints = accessor(doc, binary, at["JOINTS_0"])
                wts = accessor(doc, binary, at["WEIGHTS_0"])
                for i in range(len(pos)):
                    s = sum(wts[i])
                    m = [sum(wts[i][k] / s * jm[joints[i][k]][e] for k in range(4)) for e in range(16)]
                    pos[i] = point(m, pos[i])
                    if nor is not None:
                        nor[i] = apply(normal_matrix(m), nor[i])
            else:
                pos = [point(world[n], v) for v in pos]
                if nor is not None:
                    nm = normal_matrix(world[n])
                    nor = [apply(nm, v) for v in nor]
            attrs = {"POSITION": put(pos, "f", "VEC3", 5126)}
            if nor is not None:
                attrs["NORMAL"] = put(nor, "f", "VEC3", 5126)
            if "TEXCOORD_0" in at:
                attrs["TEXCOORD_0"] = put(accessor(doc, binary, at["TEXCOORD_0"]), "f", "VEC2", 5126)
            if "indices" in p:
                idx = put(accessor(doc, binary, p["indices"]), "I", "SCALAR", 5125)
            else:
                idx = put([[i] for i in range(len(pos))], "I", "SCALAR", 5125)
            prim = {"attributes": attrs, "indices": idx}
            if "material" in p:
                prim["material"] = p["material"]
            prims.append(prim)
        out["meshes"].append({"primitives": prims})
        out["nodes"].append({"mesh": len(out["meshes"]) - 1})
        children.append(len(out["nodes"]) - 1)
    out["nodes"].insert(0, {"children": [c + 1 for c in children]})
    out["buffers"] = [{"byteLength": len(out_buf),
                       "uri": "data:application/octet-stream;base64," + base64.b64encode(bytes(out_buf)).decode()}]
    for k in ("materials", "textures", "samplers", "images"):
        if not out[k]:
            del out[k]
    json.dump(out, open(dst, "w"))


if __name__ == "__main__":
    main()
