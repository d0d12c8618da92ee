//! `render`: stick-figure previews as animated GIFs, without Blender or ffmpeg. A fixed orthographic camera
//! (three-quarter view from above) frames the whole clip; a ground grid at the lowest point of the clip;
//! bones coloured per kinematic chain (or per joint, e.g. by DIFT correspondence); joints in foot contact
//! drawn as red dots.

use crate::error::{Error, Result};
use crate::math::Vec3;
use std::path::Path;

/// A clip in world space, Y up.
#[derive(Clone, Debug)]
pub struct StickClip {
    pub parents: Vec<i64>,
    /// `F x J` global joint positions, frame-major.
    pub positions: Vec<Vec3>,
    pub num_frames: usize,
    pub fps: f64,
    /// `F x J` foot contact flags (drawn red), if known.
    pub contacts: Option<Vec<bool>>,
    /// Colour index (into the chain palette) of the bone ending at each joint.
    pub bone_colour: Vec<usize>,
}

/// Image size and camera.
#[derive(Clone, Debug)]
pub struct RenderOptions {
    pub width: u16,
    pub height: u16,
    /// Camera azimuth around the vertical axis and elevation, degrees.
    pub azimuth: f64,
    pub elevation: f64,
    /// At most this many GIF frames per second (frames are skipped evenly beyond it).
    pub max_fps: f64,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { width: 360, height: 270, azimuth: 35.0, elevation: 20.0, max_fps: 25.0 }
    }
}

/// Palette indices.
pub const BACKGROUND: u8 = 0;
pub const GRID: u8 = 1;
pub const JOINT: u8 = 2;
pub const CONTACT: u8 = 3;
/// First chain colour; there are `CHAIN_COLOURS.len()` of them.
pub const FIRST_CHAIN: u8 = 4;
pub const CHAIN_COLOURS: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [23, 190, 207],
    [188, 189, 34],
    [127, 127, 127],
    [57, 59, 121],
];

fn palette() -> Vec<u8> {
    let mut p = vec![245, 245, 240, 200, 200, 195, 40, 40, 40, 220, 20, 20];
    for c in CHAIN_COLOURS {
        p.extend_from_slice(&c);
    }
    while p.len() < 16 * 3 {
        p.push(0);
    }
    p
}

/// Bone colours by kinematic chain: the bone ending at joint `j` takes the colour of the chain holding `j`.
pub fn chain_colours(parents: &[i64]) -> Vec<usize> {
    let chains = crate::skeleton::kinematic_chains(parents, crate::skeleton::ChainPolicy::HFirst);
    let mut out = vec![0; parents.len()];
    for (c, chain) in chains.iter().enumerate() {
        for (k, &j) in chain.iter().enumerate() {
            if k > 0 || c == 0 {
                out[j] = c % CHAIN_COLOURS.len();
            }
        }
    }
    out
}

impl StickClip {
    /// From a parsed BVH (all joints incl. non-zero End Sites); contacts from height and speed near the
    /// ground of the foot joints (by name, else the leaves that reach the ground).
    pub fn from_bvh(bvh: &crate::bvh::Bvh) -> StickClip {
        let pose = bvh.to_local_pose();
        let anim = crate::motion::Animation::from_local_pose_as_is(&pose);
        let positions = anim.global_positions();
        let mut c = StickClip {
            bone_colour: chain_colours(&anim.parents),
            parents: anim.parents.clone(),
            positions,
            num_frames: anim.num_frames,
            fps: bvh.fps(),
            contacts: None,
        };
        c.contacts = Some(c.detect_contacts(&crate::skeleton::foot_joints(&anim.names, &anim.parents)));
        c
    }

    /// From `(F, J, 13)` de-normalised features (root-relative positions + root trajectory); the contact
    /// channel gives the red dots.
    pub fn from_features(feats: &ndarray::Array3<f32>, parents: &[i64], fps: f64) -> Result<StickClip> {
        let (nf, nj, _) = feats.dim();
        let flat: Vec<f64> = feats.iter().map(|&v| v as f64).collect();
        let positions = crate::motion::recover::positions_from_features(&flat, nj)?;
        let contacts = (0..nf * nj).map(|i| feats[[i / nj, i % nj, 12]] > 0.5).collect();
        Ok(StickClip { bone_colour: chain_colours(parents), parents: parents.to_vec(), positions, num_frames: nf, fps, contacts: Some(contacts) })
    }

    fn extent(&self) -> ([f64; 3], [f64; 3]) {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &self.positions {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        (lo, hi)
    }

    /// Contact = a candidate joint within 6 % of the clip's height above its lowest point, moving slower
    /// than that height per second (loose: in-place game clips slide their feet). Candidates: `foot`, else
    /// the leaves whose lowest point is near the ground.
    pub fn detect_contacts(&self, foot: &[usize]) -> Vec<bool> {
        let nj = self.parents.len();
        let (lo, hi) = self.extent();
        let size = (hi[1] - lo[1]).max(1e-9);
        let ground = lo[1];
        let near = 0.06 * size;
        let candidates: Vec<usize> = if foot.is_empty() {
            let ch = crate::skeleton::children_of(&self.parents);
            (0..nj).filter(|&j| ch[j].is_empty() && (0..self.num_frames).any(|f| self.positions[f * nj + j][1] - ground < near)).collect()
        } else {
            foot.to_vec()
        };
        let mut out = vec![false; self.num_frames * nj];
        for f in 0..self.num_frames {
            for &j in &candidates {
                let p = self.positions[f * nj + j];
                let g = if f == 0 { 1.min(self.num_frames - 1) } else { f - 1 };
                let q = self.positions[g * nj + j];
                let speed = crate::math::norm(crate::math::sub(p, q)) * self.fps;
                out[f * nj + j] = p[1] - ground < near && speed < size;
            }
        }
        out
    }
}

/// The fixed camera: orthographic, rotated by azimuth then elevation, scaled to frame the clip.
struct Camera {
    ca: f64,
    sa: f64,
    ce: f64,
    se: f64,
    scale: f64,
    cu: f64,
    cv: f64,
    w: f64,
    h: f64,
}

impl Camera {
    fn raw(&self, p: Vec3) -> (f64, f64, f64) {
        let x1 = self.ca * p[0] - self.sa * p[2];
        let z1 = self.sa * p[0] + self.ca * p[2];
        let v = self.ce * p[1] - self.se * z1;
        let depth = self.se * p[1] + self.ce * z1;
        (x1, v, depth)
    }
    /// Pixel coordinates (x right, y down) and depth (larger = nearer the camera).
    fn project(&self, p: Vec3) -> (f64, f64, f64) {
        let (u, v, d) = self.raw(p);
        (self.w / 2.0 + (u - self.cu) * self.scale, self.h / 2.0 - (v - self.cv) * self.scale, d)
    }
}

fn grid_lines(lo: [f64; 3], hi: [f64; 3]) -> Vec<(Vec3, Vec3)> {
    let size = (hi[0] - lo[0]).max(hi[2] - lo[2]).max(hi[1] - lo[1]).max(1e-6);
    let raw = size / 6.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|&s| s >= raw).unwrap_or(10.0 * mag);
    let pad = size * 0.15;
    let (x0, x1) = (((lo[0] - pad) / step).floor() * step, ((hi[0] + pad) / step).ceil() * step);
    let (z0, z1) = (((lo[2] - pad) / step).floor() * step, ((hi[2] + pad) / step).ceil() * step);
    let y = lo[1];
    let mut out = Vec::new();
    let mut x = x0;
    while x <= x1 + 1e-9 {
        out.push(([x, y, z0], [x, y, z1]));
        x += step;
    }
    let mut z = z0;
    while z <= z1 + 1e-9 {
        out.push(([x0, y, z], [x1, y, z]));
        z += step;
    }
    out
}

struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn dot(&mut self, x: f64, y: f64, r: f64, c: u8) {
        let (x0, x1) = ((x - r).floor().max(0.0) as i64, (x + r).ceil().min(self.w as f64 - 1.0) as i64);
        let (y0, y1) = ((y - r).floor().max(0.0) as i64, (y + r).ceil().min(self.h as f64 - 1.0) as i64);
        for yy in y0..=y1 {
            for xx in x0..=x1 {
                let (dx, dy) = (xx as f64 - x, yy as f64 - y);
                if dx * dx + dy * dy <= r * r {
                    self.px[yy as usize * self.w + xx as usize] = c;
                }
            }
        }
    }
    fn line(&mut self, a: (f64, f64), b: (f64, f64), r: f64, c: u8) {
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        let n = (len * 2.0).ceil().max(1.0) as usize;
        for i in 0..=n {
            let t = i as f64 / n as f64;
            self.dot(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, r, c);
        }
    }
}

/// Render every (kept) frame as palette indices `width x height`, row-major; returns the frames and the
/// GIF delay per frame in 1/100 s.
pub fn render_frames(clip: &StickClip, opts: &RenderOptions) -> Result<(Vec<Vec<u8>>, u16)> {
    let nj = clip.parents.len();
    if clip.num_frames == 0 || nj == 0 {
        return Err(Error::invalid("nothing to render: the clip has no frames or no joints"));
    }
    if clip.positions.iter().any(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(Error::invalid("the clip has non-finite joint positions"));
    }
    let (lo, hi) = clip.extent();
    let grid = grid_lines(lo, hi);
    let (a, e) = (opts.azimuth.to_radians(), opts.elevation.to_radians());
    let mut cam = Camera { ca: a.cos(), sa: a.sin(), ce: e.cos(), se: e.sin(), scale: 1.0, cu: 0.0, cv: 0.0, w: opts.width as f64, h: opts.height as f64 };
    // frame the whole clip and the grid's inner part
    let (mut ulo, mut uhi, mut vlo, mut vhi) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for p in clip.positions.iter().copied().chain([lo, hi, [lo[0], lo[1], hi[2]], [hi[0], lo[1], lo[2]]]) {
        let (u, v, _) = cam.raw(p);
        ulo = ulo.min(u);
        uhi = uhi.max(u);
        vlo = vlo.min(v);
        vhi = vhi.max(v);
    }
    cam.scale = 0.88 * (cam.w / (uhi - ulo).max(1e-9)).min(cam.h / (vhi - vlo).max(1e-9));
    cam.cu = (ulo + uhi) / 2.0;
    cam.cv = (vlo + vhi) / 2.0;
    let stride = (clip.fps / opts.max_fps).ceil().max(1.0) as usize;
    let delay = ((100.0 * stride as f64 / clip.fps.max(1e-3)).round() as u16).max(2);
    let thick = (opts.height as f64 / 150.0).max(1.0);
    let mut bg = Canvas { w: opts.width as usize, h: opts.height as usize, px: vec![BACKGROUND; opts.width as usize * opts.height as usize] };
    for (p, q) in &grid {
        let (a, b) = (cam.project(*p), cam.project(*q));
        bg.line((a.0, a.1), (b.0, b.1), 0.5, GRID);
    }
    let mut frames = Vec::new();
    for f in (0..clip.num_frames).step_by(stride) {
        let mut cv = Canvas { w: bg.w, h: bg.h, px: bg.px.clone() };
        let pts: Vec<(f64, f64, f64)> = (0..nj).map(|j| cam.project(clip.positions[f * nj + j])).collect();
        // far bones first
        let mut bones: Vec<usize> = (1..nj).filter(|&j| clip.parents[j] >= 0).collect();
        bones.sort_by(|&i, &j| {
            let di = pts[i].2 + pts[clip.parents[i] as usize].2;
            let dj = pts[j].2 + pts[clip.parents[j] as usize].2;
            di.partial_cmp(&dj).unwrap_or(std::cmp::Ordering::Equal)
        });
        for j in bones {
            let p = clip.parents[j] as usize;
            let c = FIRST_CHAIN + (clip.bone_colour[j] % CHAIN_COLOURS.len()) as u8;
            cv.line((pts[p].0, pts[p].1), (pts[j].0, pts[j].1), thick, c);
        }
        for (j, pt) in pts.iter().enumerate() {
            let contact = clip.contacts.as_ref().map(|c| c[f * nj + j]).unwrap_or(false);
            if contact {
                cv.dot(pt.0, pt.1, thick * 2.2, CONTACT);
            } else {
                cv.dot(pt.0, pt.1, thick * 0.9, JOINT);
            }
        }
        frames.push(cv.px);
    }
    Ok((frames, delay))
}

/// Render `clip` to an animated GIF at `path` (written to a temporary file, then renamed).
pub fn write_gif(clip: &StickClip, opts: &RenderOptions, path: &Path) -> Result<()> {
    let (frames, delay) = render_frames(clip, opts)?;
    let mut bytes = Vec::new();
    {
        let mut enc = gif::Encoder::new(&mut bytes, opts.width, opts.height, &palette()).map_err(|e| Error::file(path, format!("GIF encoder: {e}")))?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(|e| Error::file(path, format!("GIF encoder: {e}")))?;
        for px in frames {
            let mut fr = gif::Frame::from_indexed_pixels(opts.width, opts.height, px, None);
            fr.delay = delay;
            enc.write_frame(&fr).map_err(|e| Error::file(path, format!("GIF encoder: {e}")))?;
        }
    }
    crate::io::write_atomic(path, &bytes)
}

/// `anytop render`: a BVH, or `(F, J, 13)` features with the skeleton's parents (from a BVH of the rig or a
/// skeleton directory of a dataset / run).
pub fn render_file(input: &Path, skeleton: Option<&Path>, fps: Option<f64>, opts: &RenderOptions, out: &Path) -> Result<()> {
    let is_bvh = input.extension().map(|e| e.eq_ignore_ascii_case("bvh")).unwrap_or(false);
    let mut clip = if is_bvh {
        StickClip::from_bvh(&crate::bvh::read_bvh(input)?)
    } else {
        let sk = skeleton.ok_or_else(|| Error::file(input, "a .npy clip needs --skeleton (a BVH of the rig, or a dataset's skeletons/<name> folder)"))?;
        let (parents, sk_fps) = if sk.is_dir() {
            let c = crate::dataset::SkeletonCond::read(sk)?;
            (c.parents, 30.0)
        } else {
            let b = crate::bvh::read_bvh(sk)?;
            let pose = b.to_local_pose();
            // the processed skeleton drops a redundant root, as preprocessing does
            (crate::motion::Animation::from_local_pose(&pose).parents, b.fps())
        };
        let a = crate::io::read_npy_f32(input)?;
        crate::io::check_shape(input, a.shape(), &[None, Some(parents.len()), Some(13)], "motion features")?;
        crate::io::check_finite(input, a.as_slice().unwrap_or(&[]))?;
        StickClip::from_features(&a.into_dimensionality().expect("checked"), &parents, sk_fps).map_err(|e| e.in_file(input))?
    };
    if let Some(f) = fps {
        clip.fps = f;
    }
    write_gif(&clip, opts, out).map_err(|e| e.in_file(input))
}
