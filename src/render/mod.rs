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
pub const CHAIN_COLOURS: [[u8; 3]; 10] =
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [148, 103, 189], [140, 86, 75], [227, 119, 194], [23, 190, 207], [188, 189, 34], [127, 127, 127], [57, 59, 121]];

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
        let anim = bvh.to_animation();
        let positions = anim.global_positions();
        let mut c = StickClip { bone_colour: chain_colours(&anim.parents), parents: anim.parents.clone(), positions, num_frames: anim.num_frames, fps: bvh.fps(), contacts: None };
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
        bounds(&self.positions)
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

/// The grid step for a clip of this extent: 1, 2 or 5 times a power of ten, about a sixth of its size.
fn grid_step(lo: [f64; 3], hi: [f64; 3]) -> f64 {
    let size = (hi[0] - lo[0]).max(hi[2] - lo[2]).max(hi[1] - lo[1]).max(1e-6);
    let raw = size / 6.0;
    let mag = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|&s| s >= raw).unwrap_or(10.0 * mag)
}

fn grid_lines(lo: [f64; 3], hi: [f64; 3], step: f64) -> Vec<(Vec3, Vec3)> {
    let size = (hi[0] - lo[0]).max(hi[2] - lo[2]).max(hi[1] - lo[1]).max(1e-6);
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
    render_panels(&[clip], &[], opts)
}

/// Clips whose body sizes ([`size_ratio`]) differ by more than this factor are taken to be in different
/// units (a generated clip in the model's units beside the user's centimetre BVH): [`render_panels`] then
/// frames each panel on its own, where one shared scale would draw the smaller clip as a dot.
pub const SHARED_SCALE_MAX_RATIO: f64 = 4.0;

/// The axis-aligned bounds (lowest, highest corner) of some points.
fn bounds(points: &[Vec3]) -> ([f64; 3], [f64; 3]) {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// The clip's body size: the median over its frames of the diagonal of the frame's bounding box (neither
/// the distance a clip travels nor whether the body stands or lies changes it by more than the body's
/// proportions do).
fn clip_size(clip: &StickClip) -> f64 {
    let nj = clip.parents.len().max(1);
    let mut diagonals: Vec<f64> = clip
        .positions
        .chunks(nj)
        .map(|frame| {
            let (lo, hi) = bounds(frame);
            (0..3).map(|a| (hi[a] - lo[a]).powi(2)).sum::<f64>().sqrt()
        })
        .filter(|d| d.is_finite())
        .collect();
    diagonals.sort_by(f64::total_cmp);
    diagonals.get(diagonals.len() / 2).copied().unwrap_or(0.0).max(1e-12)
}

/// The largest clip's body size over the smallest's ([`clip_size`]).
pub fn size_ratio(clips: &[&StickClip]) -> f64 {
    let sizes = clips.iter().map(|c| clip_size(c));
    sizes.clone().fold(0.0, f64::max) / sizes.fold(f64::INFINITY, f64::min)
}

/// Whether [`render_panels`] draws these clips at one scale: their body sizes are within
/// [`SHARED_SCALE_MAX_RATIO`] of each other.
pub fn shares_scale(clips: &[&StickClip]) -> bool {
    size_ratio(clips) <= SHARED_SCALE_MAX_RATIO
}

/// Several clips side by side, one `width x height` panel each (the frames are `n·width` wide), all drawn
/// at the same camera scale (pixels per unit: the largest that fits every clip) unless their sizes say they
/// are in different units ([`shares_scale`]; then each panel is framed on its own clip), each panel centred
/// on its own clip and labelled with `labels[i]` (if given). They play in step at the first clip's frame
/// rate; a shorter clip holds its last frame. One clip gives the same frames as [`render_frames`].
pub fn render_panels(clips: &[&StickClip], labels: &[String], opts: &RenderOptions) -> Result<(Vec<Vec<u8>>, u16)> {
    if clips.is_empty() {
        return Err(Error::invalid("nothing to render: no clips"));
    }
    for clip in clips {
        let nj = clip.parents.len();
        if clip.num_frames == 0 || nj == 0 {
            return Err(Error::invalid("nothing to render: the clip has no frames or no joints"));
        }
        if clip.positions.iter().any(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(Error::invalid("the clip has non-finite joint positions"));
        }
        if !(clip.fps.is_finite() && clip.fps > 0.0) {
            return Err(Error::invalid(format!("frame rate {} is not a positive number", clip.fps)));
        }
    }
    let (w, h) = (opts.width as usize, opts.height as usize);
    let total_w = w * clips.len();
    if total_w > u16::MAX as usize {
        return Err(Error::invalid(format!("{} panels of {w} pixels are wider than a GIF can be", clips.len())));
    }
    let (a, e) = (opts.azimuth.to_radians(), opts.elevation.to_radians());
    let extents: Vec<([f64; 3], [f64; 3])> = clips.iter().map(|c| c.extent()).collect();
    // one grid step for all panels (the largest clip's), one scale (the smallest that frames each clip);
    // clips in different units each get their own
    let shared = shares_scale(clips);
    let step = extents.iter().map(|(lo, hi)| grid_step(*lo, *hi)).fold(0.0, f64::max);
    let mut cams = Vec::new();
    for (clip, (lo, hi)) in clips.iter().zip(&extents) {
        let mut cam = Camera { ca: a.cos(), sa: a.sin(), ce: e.cos(), se: e.sin(), scale: 1.0, cu: 0.0, cv: 0.0, w: w as f64, h: h as f64 };
        // frame the whole clip and the grid's inner part
        let (mut ulo, mut uhi, mut vlo, mut vhi) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for p in clip.positions.iter().copied().chain([*lo, *hi, [lo[0], lo[1], hi[2]], [hi[0], lo[1], lo[2]]]) {
            let (u, v, _) = cam.raw(p);
            ulo = ulo.min(u);
            uhi = uhi.max(u);
            vlo = vlo.min(v);
            vhi = vhi.max(v);
        }
        cam.scale = 0.88 * (cam.w / (uhi - ulo).max(1e-9)).min(cam.h / (vhi - vlo).max(1e-9));
        cam.cu = (ulo + uhi) / 2.0;
        cam.cv = (vlo + vhi) / 2.0;
        cams.push(cam);
    }
    if shared {
        let scale = cams.iter().map(|c| c.scale).fold(f64::INFINITY, f64::min);
        cams.iter_mut().for_each(|c| c.scale = scale);
    }
    let fps0 = clips[0].fps;
    let stride = (fps0 / opts.max_fps).ceil().max(1.0) as usize;
    let delay = ((100.0 * stride as f64 / fps0.max(1e-3)).round() as u16).max(2);
    let thick = (opts.height as f64 / 150.0).max(1.0);
    let mut bg = Canvas { w: total_w, h, px: vec![BACKGROUND; total_w * h] };
    for (i, (cam, (lo, hi))) in cams.iter().zip(&extents).enumerate() {
        let mut panel = Canvas { w, h, px: vec![BACKGROUND; w * h] };
        let step = if clips.len() == 1 || !shared { grid_step(*lo, *hi) } else { step };
        for (p, q) in &grid_lines(*lo, *hi, step) {
            let (a, b) = (cam.project(*p), cam.project(*q));
            panel.line((a.0, a.1), (b.0, b.1), 0.5, GRID);
        }
        if let Some(label) = labels.get(i) {
            let k = if h >= 400 { 2 } else { 1 };
            text(&mut panel, label, 4 * k, 4 * k, k, JOINT);
        }
        if i > 0 {
            for y in 0..h {
                panel.px[y * w] = GRID;
            }
        }
        for y in 0..h {
            bg.px[y * total_w + i * w..y * total_w + (i + 1) * w].copy_from_slice(&panel.px[y * w..(y + 1) * w]);
        }
    }
    // GIF frame k shows time k·stride / fps0 of every clip
    let count = clips.iter().map(|c| ((c.num_frames as f64 - 1.0) / c.fps * fps0 / stride as f64 + 1e-9).floor() as usize + 1).max().unwrap_or(1);
    let mut frames = Vec::with_capacity(count);
    for k in 0..count {
        let t = (k * stride) as f64 / fps0;
        let mut cv = Canvas { w: total_w, h, px: bg.px.clone() };
        for (i, (clip, cam)) in clips.iter().zip(&cams).enumerate() {
            let f = if i == 0 { k * stride } else { (t * clip.fps).round() as usize }.min(clip.num_frames - 1);
            draw_pose(&mut cv, i * w, clip, cam, f, thick);
        }
        frames.push(cv.px);
    }
    Ok((frames, delay))
}

/// Draw frame `f` of `clip` into the panel of `cv` starting at column `x0`.
fn draw_pose(cv: &mut Canvas, x0: usize, clip: &StickClip, cam: &Camera, f: usize, thick: f64) {
    let nj = clip.parents.len();
    let w = cam.w;
    let pts: Vec<(f64, f64, f64)> = (0..nj).map(|j| cam.project(clip.positions[f * nj + j])).collect();
    let mut panel = PanelView { cv, x0, w: w as usize };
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
        panel.line((pts[p].0, pts[p].1), (pts[j].0, pts[j].1), thick, c);
    }
    for (j, pt) in pts.iter().enumerate() {
        let contact = clip.contacts.as_ref().map(|c| c[f * nj + j]).unwrap_or(false);
        if contact {
            panel.dot(pt.0, pt.1, thick * 2.2, CONTACT);
        } else {
            panel.dot(pt.0, pt.1, thick * 0.9, JOINT);
        }
    }
}

/// A panel of a wider canvas: drawing is clipped to its columns.
struct PanelView<'a> {
    cv: &'a mut Canvas,
    x0: usize,
    w: usize,
}

impl PanelView<'_> {
    fn dot(&mut self, x: f64, y: f64, r: f64, c: u8) {
        let (x0, x1) = ((x - r).floor().max(0.0) as i64, (x + r).ceil().min(self.w as f64 - 1.0) as i64);
        let (y0, y1) = ((y - r).floor().max(0.0) as i64, (y + r).ceil().min(self.cv.h as f64 - 1.0) as i64);
        for yy in y0..=y1 {
            for xx in x0..=x1 {
                let (dx, dy) = (xx as f64 - x, yy as f64 - y);
                if dx * dx + dy * dy <= r * r {
                    self.cv.px[yy as usize * self.cv.w + self.x0 + xx as usize] = c;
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

/// 5x7 glyphs (rows top to bottom, bit 4 = leftmost column) for labels; lower case is drawn as upper case.
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1E],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '_' => [0, 0, 0, 0, 0, 0, 0x1F],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
        '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        ',' => [0, 0, 0, 0, 0x0C, 0x04, 0x08],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '/' => [0x01, 0x01, 0x02, 0x04, 0x08, 0x10, 0x10],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        ' ' => [0; 7],
        _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0, 0x04],
    }
}

/// Draw `s` at (x, y) (top-left), `k` pixels per font pixel, as far as it fits.
fn text(cv: &mut Canvas, s: &str, x: usize, y: usize, k: usize, c: u8) {
    for (i, ch) in s.chars().enumerate() {
        let g = glyph(ch);
        let gx = x + i * 6 * k;
        if gx + 5 * k > cv.w {
            break;
        }
        for (row, bits) in g.iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) != 0 {
                    for dy in 0..k {
                        for dx in 0..k {
                            let (px, py) = (gx + col * k + dx, y + row * k + dy);
                            if py < cv.h {
                                cv.px[py * cv.w + px] = c;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Render `clip` to an animated GIF at `path` (written to a temporary file, then renamed).
pub fn write_gif(clip: &StickClip, opts: &RenderOptions, path: &Path) -> Result<()> {
    write_gif_panels(&[clip], &[], opts, path)
}

/// [`render_panels`] to an animated GIF at `path` (written to a temporary file, then renamed).
pub fn write_gif_panels(clips: &[&StickClip], labels: &[String], opts: &RenderOptions, path: &Path) -> Result<()> {
    let (frames, delay) = render_panels(clips, labels, opts)?;
    let width = opts.width * clips.len() as u16;
    let mut bytes = Vec::new();
    {
        let mut enc = gif::Encoder::new(&mut bytes, width, opts.height, &palette()).map_err(|e| Error::codec(path, "GIF encoder", e))?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(|e| Error::codec(path, "GIF encoder", e))?;
        for px in frames {
            let mut fr = gif::Frame::from_indexed_pixels(width, opts.height, px, None);
            fr.delay = delay;
            enc.write_frame(&fr).map_err(|e| Error::codec(path, "GIF encoder", e))?;
        }
    }
    crate::io::write_atomic(path, &bytes)
}

/// `anytop render`: a BVH, or `(F, J, 13)` features with the skeleton's parents (from a BVH of the rig or a
/// skeleton directory of a dataset / run).
pub fn render_file(input: &Path, skeleton: Option<&Path>, fps: Option<f64>, opts: &RenderOptions, out: &Path) -> Result<()> {
    render_files(&[input.to_path_buf()], skeleton, fps, &[], opts, out).map(|_| ())
}

/// `anytop render IN --compare OTHER...`: the clips side by side in one GIF ([`render_panels`]), labelled
/// with `labels` or, with several clips, their file names. A `.npy` clip takes its skeleton from `skeleton`,
/// else from the dataset it lies in (`DATASET/motions/<clip>.npy`). Returns warnings (clips of very
/// different sizes: different units?).
pub fn render_files(inputs: &[std::path::PathBuf], skeleton: Option<&Path>, fps: Option<f64>, labels: &[String], opts: &RenderOptions, out: &Path) -> Result<Vec<String>> {
    if inputs.is_empty() {
        return Err(Error::invalid("nothing to render: no input"));
    }
    let mut clips = Vec::new();
    for input in inputs {
        let mut clip = load_clip(input, skeleton)?;
        if let Some(f) = fps {
            clip.fps = f;
        }
        clips.push(clip);
    }
    let mut names: Vec<String> = labels.to_vec();
    if names.is_empty() && inputs.len() > 1 {
        names = inputs.iter().map(|p| p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()).collect();
    }
    let mut warnings = Vec::new();
    let refs: Vec<&StickClip> = clips.iter().collect();
    if !shares_scale(&refs) {
        warnings.push(format!("the clips' sizes differ {:.1}x (different units?): each panel is drawn at its own scale", size_ratio(&refs)));
    }
    write_gif_panels(&refs, &names, opts, out).map_err(|e| e.in_file(&inputs[0]))?;
    Ok(warnings)
}

/// One input of `render`: a BVH, or a `.npy` feature clip with its skeleton.
fn load_clip(input: &Path, skeleton: Option<&Path>) -> Result<StickClip> {
    let is_bvh = input.extension().map(|e| e.eq_ignore_ascii_case("bvh")).unwrap_or(false);
    if is_bvh {
        return Ok(StickClip::from_bvh(&crate::bvh::read_bvh(input)?));
    }
    let (parents, sk_fps) = match skeleton {
        Some(sk) if sk.is_dir() => (crate::dataset::SkeletonCond::read(sk)?.parents, 30.0),
        Some(sk) => {
            let b = crate::bvh::read_bvh(sk)?;
            // the processed skeleton drops a redundant root, as preprocessing does
            (b.to_animation().without_redundant_root().parents, b.fps())
        }
        None => dataset_skeleton(input).ok_or_else(|| {
            Error::file(input, "a .npy clip needs --skeleton (a BVH of the rig, or a dataset's skeletons/<name> folder) unless it lies in a dataset's motions/ folder")
        })??,
    };
    let a = crate::io::read_npy_f32(input)?;
    crate::io::check_shape(input, a.shape(), &[None, Some(parents.len()), Some(crate::motion::FEATURE_LEN)], "motion features")?;
    crate::io::check_finite(input, a.as_slice().unwrap_or(&[]))?;
    StickClip::from_features(&a.into_dimensionality().expect("checked"), &parents, sk_fps).map_err(|e| e.in_file(input))
}

/// The skeleton (parents, fps) of `DATASET/motions/<clip>.npy` from the dataset's manifest.
fn dataset_skeleton(input: &Path) -> Option<Result<(Vec<i64>, f64)>> {
    let motions = input.parent()?;
    let data = motions.parent()?;
    if motions.file_name()? != "motions" || !data.join("dataset.json").is_file() {
        return None;
    }
    let file = format!("motions/{}", input.file_name()?.to_string_lossy());
    let m = match crate::dataset::Manifest::read(data) {
        Ok(m) => m,
        Err(e) => return Some(Err(e)),
    };
    let s = m.skeletons.iter().find(|s| s.clips.iter().any(|c| c.file == file))?;
    Some(crate::dataset::SkeletonCond::read(&data.join(&s.dir)).map(|c| (c.parents, s.fps)))
}
