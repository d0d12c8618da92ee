//! Writing a generated clip back into the user's glTF file: `<stem>_animated.glb` is the user's file with
//! everything in it kept (its JSON values, its binary buffer byte for byte) and one animation added, on the
//! user's own joint nodes.
//!
//! The clip (processed skeleton, normalised space) is first put on the user's rig as `import` read it
//! ([`OriginalRig::user_globals`]: rotations relative to the bind pose, positions in the file's units and
//! facing), then turned into node transforms: each imported joint's world matrix is `T(p / scale) ·
//! R(G · B) · S(B)`, with `G` its global rotation on the rig and `B` its bind matrix (rotation and scale);
//! every other node (the armature, helper joints `import` dropped, meshes) keeps its own transform, so a
//! helper stays at its rest transform under its animated parent. The animated nodes get local rotations
//! `W_parent⁻¹ · W` and, where they differ from the node's own translation / scale (the root, or a bind
//! pose that is not the nodes' default pose), translations / scales. Re-importing the file gives the
//! clip's joint positions back (checked in `tests/gltf_export.rs`).
//!
//! A `.glb` keeps its binary chunk as it is and gets the animation data appended; a `.gltf` with external
//! buffers and images is packed into one `.glb` (its buffers and images copied into the binary chunk, the
//! buffer views re-pointed there; their bytes and every accessor unchanged).

use super::{invert, mat_mul, node_order, position, rotation, trs, ImportedRig, Mat};
use crate::bvh::Bvh;
use crate::error::{Error, Result};
use crate::math::{Quat, Vec3};
use crate::motion::retarget::OriginalRig;
use crate::motion::{FaceJoints, Placement};
use crate::skeleton::Animation;
use serde::de::{Deserializer, MapAccess, Visitor};
use serde::ser::{SerializeMap, Serializer};
use serde::{Deserialize, Serialize};
// `raw_value` is enabled on serde_json by gltf-json; the raw text of every value we do not edit is kept
use serde_json::value::RawValue;
use std::path::{Path, PathBuf};

/// A user's glTF rig, ready to receive generated clips.
pub struct GltfRig {
    /// The user's `.glb` / `.gltf` file.
    pub path: PathBuf,
    /// The rig as imported (its rest-pose clip) and how preprocessing placed it.
    pub rig: OriginalRig,
    /// Per processed joint: its glTF node and bind-pose world matrix (`None`: an End Site).
    joints: Vec<Option<(usize, Mat)>>,
    /// The position scale of the import (BVH units per file unit).
    scale: f64,
}

impl GltfRig {
    /// `rest`: the imported rest-pose clip the features are relative to (its bind pose when `bind_rest`, as
    /// [`OriginalRig::from_bvh`]); `names`: the processed skeleton's joints (the imported joints and their End
    /// Sites).
    pub fn new(path: &Path, imported: &ImportedRig, rest: Bvh, names: &[String], face: &FaceJoints, placement: Placement, bind_rest: bool) -> Result<GltfRig> {
        let joints: Vec<Option<(usize, Mat)>> = names.iter().map(|n| imported.names.iter().position(|m| m == n).map(|k| (imported.nodes[k], imported.bind[k]))).collect();
        if joints.iter().flatten().count() < 2 {
            return Err(Error::file(path, "the processed skeleton does not match the file's joints: cannot write clips onto it"));
        }
        Ok(GltfRig { path: path.to_path_buf(), rig: OriginalRig::from_bvh(rest, face, placement, bind_rest), joints, scale: imported.scale })
    }

    /// The node of each processed joint (`None`: an End Site, which has no node).
    pub fn joint_nodes(&self) -> Vec<Option<usize>> {
        self.joints.iter().map(|j| j.map(|(n, _)| n)).collect()
    }

    /// Write `<out>`: the user's file with `anim` (processed skeleton, normalised space, `fps`) added as an
    /// animation named `name` (written to a temporary file, then renamed).
    pub fn write_animated(&self, anim: &Animation, fps: f64, name: &str, out: &Path) -> Result<()> {
        let bytes = self.animated(anim, fps, name)?;
        crate::io::write_atomic(out, &bytes)
    }

    /// The bytes of the animated `.glb`.
    pub fn animated(&self, anim: &Animation, fps: f64, name: &str) -> Result<Vec<u8>> {
        let path = &self.path;
        if anim.num_joints() != self.joints.len() {
            return Err(Error::invalid(format!("the clip has {} joints, the rig of {} has {}", anim.num_joints(), path.display(), self.joints.len())));
        }
        if anim.num_frames == 0 || !fps.is_finite() || fps <= 0.0 {
            return Err(Error::invalid("nothing to write: the clip has no frames or no frame rate"));
        }
        let src = Source::read(path)?;
        let (doc, buffers) = super::load_document(path)?;
        let tracks = self.node_tracks(&doc, anim)?;
        let nf = anim.num_frames;

        // the animation data: key times, then per track its values (f32, little-endian)
        let mut data: Vec<u8> = Vec::new();
        let times: Vec<f32> = (0..nf).map(|f| (f as f64 / fps) as f32).collect();
        if times.windows(2).any(|w| w[1] <= w[0]) {
            return Err(Error::invalid(format!("{nf} frames at {fps} fps do not give increasing f32 key times")));
        }
        times.iter().for_each(|t| data.extend_from_slice(&t.to_le_bytes()));
        let mut outputs = Vec::new(); // (offset, type, node, path)
        for tr in &tracks {
            let off = data.len();
            tr.values.iter().for_each(|v| data.extend_from_slice(&v.to_le_bytes()));
            outputs.push((off, tr.kind.accessor_type(), tr.node, tr.kind.path()));
        }

        let mut root = Ordered::parse(&src.json, path)?;
        let n_acc = root.array_len("accessors", path)?;
        let simple = src.glb && src.bin.is_some() && doc.buffers().count() == 1 && matches!(doc.buffers().next().map(|b| b.source()), Some(gltf::buffer::Source::Bin));
        let mut bin = match (&src.bin, simple) {
            // keep the binary chunk as it is, append after it
            (Some(b), true) => b.clone(),
            _ => self.pack_buffers(&mut root, &doc, &buffers)?,
        };
        self.embed_images(&mut root, &mut bin)?;
        let n_views = root.array_len("bufferViews", path)?;
        pad4(&mut bin, 0);
        let view_offset = bin.len();
        bin.extend_from_slice(&data);
        pad4(&mut bin, 0);
        let view = serde_json::json!({"buffer": 0, "byteOffset": view_offset, "byteLength": data.len()});
        let mut accessors = vec![serde_json::json!({
            "bufferView": n_views, "byteOffset": 0, "componentType": 5126, "count": nf, "type": "SCALAR",
            "min": [times[0] as f64], "max": [times[nf - 1] as f64]
        })];
        let mut channels = Vec::new();
        let mut samplers = Vec::new();
        for (k, (off, ty, node, p)) in outputs.iter().enumerate() {
            accessors.push(serde_json::json!({"bufferView": n_views, "byteOffset": off, "componentType": 5126, "count": nf, "type": ty}));
            samplers.push(serde_json::json!({"input": n_acc, "output": n_acc + 1 + k, "interpolation": "LINEAR"}));
            channels.push(serde_json::json!({"sampler": k, "target": {"node": node, "path": p}}));
        }
        let existing: Vec<String> = doc.animations().filter_map(|a| a.name().map(String::from)).collect();
        let mut anim_name = name.to_string();
        let mut k = 2;
        while existing.contains(&anim_name) {
            anim_name = format!("{name}_{k}");
            k += 1;
        }
        let animation = serde_json::json!({"name": anim_name, "channels": channels, "samplers": samplers});
        root.push("bufferViews", &[view], path)?;
        root.push("accessors", &accessors, path)?;
        root.push("animations", &[animation], path)?;
        // the binary buffer's length
        let mut buffers_json: Vec<serde_json::Value> = root.get_array("buffers", path)?.unwrap_or_default();
        if simple {
            buffers_json[0]["byteLength"] = serde_json::json!(bin.len());
        } else {
            buffers_json = vec![serde_json::json!({"byteLength": bin.len()})];
        }
        root.set("buffers", &buffers_json);
        let mut json = root.to_string().into_bytes();
        pad4(&mut json, b' ');
        Ok(glb(&json, &bin))
    }

    /// Per animated node: its local rotations (and translations / scales where they move) for every frame.
    fn node_tracks(&self, doc: &gltf::Document, anim: &Animation) -> Result<Vec<Track>> {
        let (g_user, p_raw) = self.rig.user_globals(anim)?;
        let nodes: Vec<gltf::Node> = doc.nodes().collect();
        let nn = nodes.len();
        let mut parent = vec![usize::MAX; nn];
        for n in &nodes {
            for c in n.children() {
                parent[c.index()] = n.index();
            }
        }
        let defaults: Vec<([f64; 3], Quat, [f64; 3])> = nodes
            .iter()
            .map(|n| {
                let (t, r, s) = n.transform().decomposed();
                (t.map(|v| v as f64), super::gltf_quat(r), s.map(|v| v as f64))
            })
            .collect();
        let rest_local: Vec<Mat> = defaults.iter().map(|(t, r, s)| trs(*t, *r, *s)).collect();
        let order = node_order(&parent);
        let nj = self.joints.len();
        let mut joint_of_node = vec![None; nn];
        for (j, jn) in self.joints.iter().enumerate() {
            if let Some((n, _)) = jn {
                if *n >= nn {
                    return Err(Error::file(&self.path, format!("joint node {n} is not in the file (it has {nn} nodes): was the file changed?")));
                }
                joint_of_node[*n] = Some(j);
            }
        }
        let bind_rs: Vec<Option<(Quat, [f64; 3])>> = self.joints.iter().map(|jn| jn.map(|(_, b)| (rotation(&b), column_norms(&b)))).collect();
        // the rig's size in file units (for what counts as a moving translation)
        let bind_pos: Vec<Vec3> = self.joints.iter().flatten().map(|(_, b)| position(b)).collect();
        let size = (0..3)
            .map(|a| bind_pos.iter().map(|p| p[a]).fold(f64::NEG_INFINITY, f64::max) - bind_pos.iter().map(|p| p[a]).fold(f64::INFINITY, f64::min))
            .fold(0.0, f64::max)
            .max(1e-9);
        let animated: Vec<usize> = order.iter().copied().filter(|&n| joint_of_node[n].is_some()).collect();
        let nf = anim.num_frames;
        let mut local_t = vec![Vec::with_capacity(nf); nn];
        let mut local_r = vec![Vec::with_capacity(nf); nn];
        let mut local_s = vec![Vec::with_capacity(nf); nn];
        let mut parent_scale = vec![1.0f64; nn];
        let mut world = vec![[[0.0; 4]; 4]; nn];
        for f in 0..nf {
            for &n in &order {
                world[n] = match joint_of_node[n] {
                    Some(j) => {
                        let (br, bs) = bind_rs[j].expect("a joint with a node");
                        let p = p_raw[f * nj + j];
                        trs([p[0] / self.scale, p[1] / self.scale, p[2] / self.scale], g_user[f * nj + j] * br, bs)
                    }
                    None if parent[n] == usize::MAX => rest_local[n],
                    None => mat_mul(&world[parent[n]], &rest_local[n]),
                };
            }
            for &n in &animated {
                let local = if parent[n] == usize::MAX {
                    world[n]
                } else {
                    let inv = invert(&world[parent[n]]).ok_or_else(|| Error::file(&self.path, format!("node {n}'s parent has a singular transform")))?;
                    if f == 0 {
                        let s = column_norms(&world[parent[n]]);
                        parent_scale[n] = (s[0] + s[1] + s[2]) / 3.0;
                    }
                    mat_mul(&inv, &world[n])
                };
                local_t[n].push(position(&local));
                local_r[n].push(rotation(&local));
                local_s[n].push(column_norms(&local));
            }
        }
        let root_node = self.joints.first().and_then(|j| j.map(|(n, _)| n));
        let mut out = Vec::new();
        for &n in &animated {
            let (t0, r0, s0) = defaults[n];
            // rotations: unit, on the hemisphere of the previous key (and of the node's own rotation first)
            let mut prev = r0;
            let mut values = Vec::with_capacity(nf * 4);
            for q in &local_r[n] {
                let mut q = q.normalized();
                if q.w * prev.w + q.x * prev.x + q.y * prev.y + q.z * prev.z < 0.0 {
                    q = -q;
                }
                prev = q;
                let v = [q.x as f32, q.y as f32, q.z as f32, q.w as f32];
                let l = v.iter().map(|&c| (c as f64).powi(2)).sum::<f64>().sqrt();
                values.extend(v.iter().map(|&c| (c as f64 / l) as f32));
            }
            out.push(Track { node: n, kind: Kind::Rotation, values });
            let moved_t = local_t[n].iter().map(|t| crate::math::norm(crate::math::sub(*t, t0))).fold(0.0, f64::max) * parent_scale[n];
            if Some(n) == root_node || moved_t > 1e-5 * size {
                out.push(Track { node: n, kind: Kind::Translation, values: local_t[n].iter().flat_map(|t| t.map(|v| v as f32)).collect() });
            }
            let moved_s = local_s[n].iter().map(|s| (0..3).map(|a| (s[a] - s0[a]).abs() / s0[a].abs().max(1e-12)).fold(0.0, f64::max)).fold(0.0, f64::max);
            if moved_s > 1e-5 {
                out.push(Track { node: n, kind: Kind::Scale, values: local_s[n].iter().flat_map(|s| s.map(|v| v as f32)).collect() });
            }
        }
        Ok(out)
    }

    /// Pack a `.gltf`'s (or a multi-buffer `.glb`'s) buffers into one binary chunk (buffer 0 of the `.glb`),
    /// re-pointing the buffer views.
    fn pack_buffers(&self, root: &mut Ordered, doc: &gltf::Document, buffers: &[Vec<u8>]) -> Result<Vec<u8>> {
        let path = &self.path;
        if doc.extensions_used().any(|e| e == "EXT_meshopt_compression" || e == "KHR_meshopt_compression") {
            return Err(Error::file(path, "meshopt-compressed buffers cannot be repacked into a .glb: export the file as .glb"));
        }
        let mut bin = Vec::new();
        let mut base = Vec::with_capacity(buffers.len());
        for (b, data) in doc.buffers().zip(buffers) {
            pad4(&mut bin, 0);
            base.push(bin.len());
            bin.extend_from_slice(&data[..b.length()]);
        }
        let mut views: Vec<serde_json::Value> = root.get_array("bufferViews", path)?.unwrap_or_default();
        for v in views.iter_mut() {
            let b = v["buffer"].as_u64().unwrap_or(0) as usize;
            let off = v.get("byteOffset").and_then(|o| o.as_u64()).unwrap_or(0) as usize;
            let Some(&at) = base.get(b) else { return Err(Error::file(path, format!("a buffer view names buffer {b}, which does not exist"))) };
            v["buffer"] = serde_json::json!(0);
            v["byteOffset"] = serde_json::json!(at + off);
        }
        if !views.is_empty() {
            root.set("bufferViews", &views);
        }
        Ok(bin)
    }

    /// Copy the images stored in external files into `bin` (a `.glb` is one file; the written one is
    /// elsewhere than the user's), each as a new buffer view with its MIME type.
    fn embed_images(&self, root: &mut Ordered, bin: &mut Vec<u8>) -> Result<()> {
        let path = &self.path;
        let mut images: Vec<serde_json::Value> = root.get_array("images", path)?.unwrap_or_default();
        if !images.iter().any(|im| im.get("uri").and_then(|u| u.as_str()).is_some_and(|u| !u.starts_with("data:"))) {
            return Ok(());
        }
        let mut views: Vec<serde_json::Value> = root.get_array("bufferViews", path)?.unwrap_or_default();
        for im in images.iter_mut() {
            let Some(uri) = im.get("uri").and_then(|u| u.as_str()).map(String::from) else { continue };
            if uri.starts_with("data:") {
                continue;
            }
            let p = super::uri_path(path, &uri);
            let bytes = std::fs::read(&p).map_err(|e| Error::io(&p, e))?;
            let mime = match im.get("mimeType").and_then(|m| m.as_str()) {
                Some(m) => m.to_string(),
                None => image_mime(&bytes).ok_or_else(|| Error::file(&p, "unknown image format (not PNG, JPEG, WebP or KTX2)"))?.to_string(),
            };
            pad4(bin, 0);
            views.push(serde_json::json!({"buffer": 0, "byteOffset": bin.len(), "byteLength": bytes.len()}));
            bin.extend_from_slice(&bytes);
            let obj = im.as_object_mut().ok_or_else(|| Error::file(path, "an image is not a JSON object"))?;
            obj.remove("uri");
            obj.insert("bufferView".into(), serde_json::json!(views.len() - 1));
            obj.insert("mimeType".into(), serde_json::json!(mime));
        }
        root.set("bufferViews", &views);
        root.set("images", &images);
        Ok(())
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Translation,
    Rotation,
    Scale,
}

impl Kind {
    fn path(self) -> &'static str {
        match self {
            Kind::Translation => "translation",
            Kind::Rotation => "rotation",
            Kind::Scale => "scale",
        }
    }
    fn accessor_type(self) -> &'static str {
        if self == Kind::Rotation {
            "VEC4"
        } else {
            "VEC3"
        }
    }
}

/// One animation channel: a node's values for every frame (x, y, z[, w] per frame).
struct Track {
    node: usize,
    kind: Kind,
    values: Vec<f32>,
}

fn column_norms(m: &Mat) -> [f64; 3] {
    [0, 1, 2].map(|j| (0..3).map(|i| m[i][j] * m[i][j]).sum::<f64>().sqrt())
}

fn pad4(v: &mut Vec<u8>, with: u8) {
    while v.len() & 3 != 0 {
        v.push(with);
    }
}

fn image_mime(b: &[u8]) -> Option<&'static str> {
    if b.starts_with(&[0x89, b'P', b'N', b'G']) {
        Some("image/png")
    } else if b.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some("image/jpeg")
    } else if b.len() >= 12 && &b[0..4] == b"RIFF" && &b[8..12] == b"WEBP" {
        Some("image/webp")
    } else if b.starts_with(&[0xAB, b'K', b'T', b'X', b' ', b'2', b'0']) {
        Some("image/ktx2")
    } else {
        None
    }
}

/// A `.glb` from its JSON (padded to a multiple of 4 bytes with spaces) and binary chunk (padded with zeros).
pub fn glb(json: &[u8], bin: &[u8]) -> Vec<u8> {
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(json);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(bin);
    out
}

/// The user's file: its JSON text and, for a `.glb`, its binary chunk as stored.
struct Source {
    json: String,
    bin: Option<Vec<u8>>,
    glb: bool,
}

impl Source {
    fn read(path: &Path) -> Result<Source> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        if !bytes.starts_with(b"glTF") {
            let json = String::from_utf8(bytes).map_err(|_| Error::file(path, "neither a .glb (no 'glTF' header) nor UTF-8 glTF JSON"))?;
            return Ok(Source { json, bin: None, glb: false });
        }
        let u32_at = |o: usize| -> Option<usize> { bytes.get(o..o + 4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize) };
        let bad = |why: &str| Error::file(path, format!("malformed .glb: {why}"));
        if u32_at(4) != Some(2) {
            return Err(bad("not glTF version 2"));
        }
        let total = u32_at(8).ok_or_else(|| bad("truncated header"))?.min(bytes.len());
        let (mut json, mut bin) = (None, None);
        let mut o = 12;
        while o + 8 <= total {
            let len = u32_at(o).expect("in range");
            let kind = &bytes[o + 4..o + 8];
            let data = bytes.get(o + 8..o + 8 + len).ok_or_else(|| bad("a chunk runs past the end of the file"))?;
            if kind == b"JSON" && json.is_none() {
                json = Some(String::from_utf8(data.to_vec()).map_err(|_| bad("the JSON chunk is not UTF-8"))?);
            } else if kind == b"BIN\0" && bin.is_none() {
                bin = Some(data.to_vec());
            }
            o += 8 + len;
        }
        Ok(Source { json: json.ok_or_else(|| bad("no JSON chunk"))?, bin, glb: true })
    }
}

/// A JSON object with its keys in file order and each value's text as it was.
struct Ordered(Vec<(String, Box<RawValue>)>);

impl Ordered {
    fn parse(text: &str, path: &Path) -> Result<Ordered> {
        serde_json::from_str(text.trim_end_matches([' ', '\0', '\n', '\r', '\t'])).map_err(|e| Error::codec(path, "the glTF JSON does not parse", e))
    }
    fn find(&self, key: &str) -> Option<usize> {
        self.0.iter().position(|(k, _)| k == key)
    }
    fn raw_array(&self, key: &str, path: &Path) -> Result<Option<Vec<Box<RawValue>>>> {
        match self.find(key) {
            None => Ok(None),
            Some(i) => serde_json::from_str(self.0[i].1.get()).map(Some).map_err(|e| Error::codec(path, format!("glTF '{key}' is not an array"), e)),
        }
    }
    fn array_len(&self, key: &str, path: &Path) -> Result<usize> {
        Ok(self.raw_array(key, path)?.map(|a| a.len()).unwrap_or(0))
    }
    fn get_array(&self, key: &str, path: &Path) -> Result<Option<Vec<serde_json::Value>>> {
        match self.find(key) {
            None => Ok(None),
            Some(i) => serde_json::from_str(self.0[i].1.get()).map(Some).map_err(|e| Error::codec(path, format!("glTF '{key}' is not an array"), e)),
        }
    }
    fn put(&mut self, key: &str, raw: Box<RawValue>) {
        match self.find(key) {
            Some(i) => self.0[i].1 = raw,
            None => self.0.push((key.to_string(), raw)),
        }
    }
    /// Append `items` to the array `key` (created if missing), keeping the existing items' text.
    fn push(&mut self, key: &str, items: &[serde_json::Value], path: &Path) -> Result<()> {
        let mut a = self.raw_array(key, path)?.unwrap_or_default();
        for it in items {
            a.push(serde_json::value::to_raw_value(it).expect("JSON values serialise"));
        }
        let raw = serde_json::value::to_raw_value(&a).expect("JSON values serialise");
        self.put(key, raw);
        Ok(())
    }
    fn set(&mut self, key: &str, items: &[serde_json::Value]) {
        let raw = serde_json::value::to_raw_value(items).expect("JSON values serialise");
        self.put(key, raw);
    }
}

impl std::fmt::Display for Ordered {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&serde_json::to_string(self).map_err(|_| std::fmt::Error)?)
    }
}

impl Serialize for Ordered {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<'de> Deserialize<'de> for Ordered {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Ordered, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Ordered;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut a: A) -> std::result::Result<Ordered, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = a.next_entry::<String, Box<RawValue>>()? {
                    out.push((k, v));
                }
                Ok(Ordered(out))
            }
        }
        d.deserialize_map(V)
    }
}
