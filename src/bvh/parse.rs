//! BVH text → [`Bvh`]. A hand-written parser: hierarchy by tokens (with line numbers), motion by lines.

use super::{Bvh, BvhJoint, Channel};
use crate::error::{Error, Result};
use std::path::Path;

/// Read and parse a BVH file.
pub fn read_bvh(path: impl AsRef<Path>) -> Result<Bvh> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if bytes.starts_with(b"glTF") || bytes.iter().take(4096).any(|&b| b == 0) {
        let what = if bytes.starts_with(b"glTF") { "a binary glTF (.glb): `anytop import` converts it to BVH" } else { "binary data" };
        return Err(Error::file(path, format!("not a BVH file ({what})")));
    }
    let text = String::from_utf8_lossy(&bytes);
    parse_bvh(&text, path)
}

/// At most 40 characters of `s`, control characters escaped: what an error message quotes of a token.
fn excerpt(s: &str) -> String {
    crate::error::excerpt(s, 40)
}

struct Tokens<'a> {
    toks: Vec<(usize, &'a str)>,
    pos: usize,
    last_line: usize,
}

impl<'a> Tokens<'a> {
    fn next(&mut self) -> Option<(usize, &'a str)> {
        let t = self.toks.get(self.pos).copied();
        if let Some((l, _)) = t {
            self.last_line = l;
        }
        self.pos += 1;
        t
    }
    fn peek(&self) -> Option<(usize, &'a str)> {
        self.toks.get(self.pos).copied()
    }
}

/// Parse BVH text; `path` is only used in error messages.
pub fn parse_bvh(text: &str, path: &Path) -> Result<Bvh> {
    let err = |line: usize, msg: String| Error::Parse { path: path.to_path_buf(), line, msg };
    let lines: Vec<&str> = text.lines().collect();
    // Locate MOTION (a line whose first token is MOTION).
    let motion_line = lines.iter().position(|l| l.split_whitespace().next().map(|t| t.eq_ignore_ascii_case("MOTION")) == Some(true));
    let hier_end = motion_line.unwrap_or(lines.len());
    let mut t = tokenize_hierarchy(&lines[..hier_end]);
    expect_hierarchy_keyword(&mut t, &err)?;
    let h = read_hierarchy(&mut t, &err)?;
    let ml = validate_hierarchy(&h, &t, motion_line, hier_end, lines.len(), &err)?;
    let header = read_motion_header(&lines, ml, &err)?;
    let (motion, extra) = read_frames(&lines, &header, h.channel_count, &err)?;
    let mut warnings = Vec::new();
    if extra > 0 {
        warnings.push(format!("{}: {extra} motion row(s) beyond 'Frames: {}' ignored", path.display(), header.num_frames));
    }
    Ok(Bvh { joints: h.joints, frame_time: header.frame_time, num_frames: header.num_frames, motion, warnings })
}

/// The joints read so far from HIERARCHY, the joints still open (innermost last), and the channels declared.
#[derive(Default)]
struct Hierarchy {
    joints: Vec<BvhJoint>,
    stack: Vec<usize>,
    channel_count: usize,
    roots: usize,
}

/// The values of the MOTION header, and the index of the first line after it.
struct MotionHeader {
    num_frames: usize,
    frame_time: f64,
    first_row: usize,
}

/// The whitespace-separated tokens of the HIERARCHY lines, each with its 1-based line number.
fn tokenize_hierarchy<'a>(lines: &[&'a str]) -> Tokens<'a> {
    let mut toks = Vec::new();
    for (i, l) in lines.iter().enumerate() {
        // a `#` starts a comment, but `End Site #name: X` keeps the name as a token pair
        for t in l.split_whitespace() {
            toks.push((i + 1, t));
        }
    }
    Tokens { toks, pos: 0, last_line: 1 }
}

/// The `HIERARCHY` keyword that opens the file.
fn expect_hierarchy_keyword<E: Fn(usize, String) -> Error>(t: &mut Tokens, err: &E) -> Result<()> {
    match t.next() {
        Some((_, h)) if h.eq_ignore_ascii_case("HIERARCHY") => Ok(()),
        Some((l, h)) => Err(err(l, format!("expected HIERARCHY, found '{}'", excerpt(h)))),
        None => Err(err(1, "empty file: expected HIERARCHY".into())),
    }
}

/// The joints of the HIERARCHY block: a state machine over its tokens.
fn read_hierarchy<E: Fn(usize, String) -> Error>(t: &mut Tokens, err: &E) -> Result<Hierarchy> {
    let mut h = Hierarchy::default();
    while let Some((line, tok)) = t.next() {
        let upper = tok.to_ascii_uppercase();
        match upper.as_str() {
            "ROOT" | "JOINT" => read_joint(t, &mut h, line, &upper, err)?,
            "END" => read_end_site(t, &mut h, line, err)?,
            "}" => {
                if h.stack.pop().is_none() {
                    return Err(err(line, "unbalanced braces: '}' without an open joint".into()));
                }
            }
            "{" => return Err(err(line, "unexpected '{'".into())),
            "OFFSET" | "CHANNELS" => return Err(err(line, format!("{} outside a joint header (or repeated)", excerpt(tok)))),
            _ => return Err(err(line, format!("unexpected token '{}' in HIERARCHY", excerpt(tok)))),
        }
    }
    Ok(h)
}

/// A `ROOT` or `JOINT` header (`upper` is the keyword) up to its channels; the joint stays open.
fn read_joint<E: Fn(usize, String) -> Error>(t: &mut Tokens, h: &mut Hierarchy, line: usize, upper: &str, err: &E) -> Result<()> {
    if upper == "ROOT" {
        h.roots += 1;
        if h.roots > 1 {
            return Err(err(line, "several ROOT joints: only single-root hierarchies are supported".into()));
        }
        if !h.stack.is_empty() {
            return Err(err(line, "ROOT inside another joint (unbalanced braces?)".into()));
        }
    } else if h.stack.is_empty() {
        if h.joints.is_empty() {
            return Err(err(line, "JOINT before any ROOT".into()));
        }
        return Err(err(line, "JOINT outside the ROOT's braces: several roots or unbalanced braces".into()));
    }
    let Some((l2, name)) = t.next() else { return Err(err(line, "truncated hierarchy: joint name missing".into())) };
    if name == "{" {
        return Err(err(l2, format!("{upper} without a name")));
    }
    let parent = h.stack.last().copied();
    if let Some(p) = parent {
        if h.joints[p].end_site {
            return Err(err(line, "a joint inside an End Site".into()));
        }
    }
    expect_open(t, err)?;
    let offset = expect_offset(t, err)?;
    let mut channels = Vec::new();
    if let Some((l3, c)) = t.peek() {
        if c.eq_ignore_ascii_case("CHANNELS") {
            t.next();
            channels = parse_channels(t, l3, err)?;
        }
    }
    h.joints.push(BvhJoint { name: name.to_string(), parent, offset, channels, end_site: false, first_channel: h.channel_count });
    h.channel_count += h.joints.last().unwrap().channels.len();
    h.stack.push(h.joints.len() - 1);
    Ok(())
}

/// An `End Site [#name: X] { OFFSET x y z }` block (after its `End` on `line`).
fn read_end_site<E: Fn(usize, String) -> Error>(t: &mut Tokens, h: &mut Hierarchy, line: usize, err: &E) -> Result<()> {
    match t.next() {
        Some((_, s)) if s.eq_ignore_ascii_case("SITE") => {}
        Some((l, s)) => return Err(err(l, format!("expected 'Site' after 'End', found '{}'", excerpt(s)))),
        None => return Err(err(line, "truncated hierarchy after 'End'".into())),
    }
    let Some(&parent) = h.stack.last() else { return Err(err(line, "End Site outside any joint".into())) };
    let name = end_site_name(t, line).unwrap_or_else(|| format!("{}_end_site", h.joints[parent].name));
    expect_open(t, err)?;
    let offset = expect_offset(t, err)?;
    match t.next() {
        Some((_, "}")) => {}
        Some((l, s)) => return Err(err(l, format!("expected '}}' closing End Site, found '{}'", excerpt(s)))),
        None => return Err(err(t.last_line, "truncated hierarchy: End Site not closed".into())),
    }
    h.joints.push(BvhJoint { name, parent: Some(parent), offset, channels: vec![], end_site: true, first_channel: h.channel_count });
    Ok(())
}

/// The name an End Site gives in a comment on its `End Site` line (`#name: X` or `#X`), consuming the comment.
fn end_site_name(t: &mut Tokens, line: usize) -> Option<String> {
    let (l, s) = t.peek()?;
    if l != line || !s.starts_with('#') {
        return None;
    }
    let mut parts = Vec::new();
    while let Some((l2, s2)) = t.peek() {
        if l2 != line {
            break;
        }
        parts.push(s2);
        t.next();
    }
    let joined = parts.join(" ");
    let joined = joined.trim_start_matches('#').trim();
    let joined = joined.strip_prefix("name:").unwrap_or(joined).trim();
    (!joined.is_empty()).then(|| joined.to_string())
}

/// A complete hierarchy: every joint closed, a ROOT, and a MOTION section after it (whose line index it returns).
fn validate_hierarchy<E: Fn(usize, String) -> Error>(h: &Hierarchy, t: &Tokens, motion_line: Option<usize>, hier_end: usize, num_lines: usize, err: &E) -> Result<usize> {
    if let Some(&open) = h.stack.last() {
        let line = if motion_line.is_some() { hier_end } else { t.last_line };
        return Err(err(line, format!("truncated hierarchy or unbalanced braces: joint '{}' is never closed", h.joints[open].name)));
    }
    if h.joints.is_empty() {
        return Err(err(t.last_line, "no ROOT joint in HIERARCHY".into()));
    }
    motion_line.ok_or_else(|| err(num_lines.max(1), "truncated file: no MOTION section".into()))
}

/// The next non-empty line from index `*li` on, trimmed, with its 1-based line number; advances `*li` past it.
fn next_nonempty<'a>(lines: &[&'a str], li: &mut usize) -> Option<(usize, &'a str)> {
    while *li < lines.len() {
        let l = lines[*li].trim();
        *li += 1;
        if !l.is_empty() {
            return Some((*li, l));
        }
    }
    None
}

/// The MOTION header after line index `ml`: `Frames: N` / `Frame Time: t` (possibly without spaces after ':').
fn read_motion_header<E: Fn(usize, String) -> Error>(lines: &[&str], ml: usize, err: &E) -> Result<MotionHeader> {
    let mut li = ml + 1;
    let (fl, frames_line) = next_nonempty(lines, &mut li).ok_or_else(|| err(ml + 1, "truncated MOTION: 'Frames:' missing".into()))?;
    let num_frames = header_value(frames_line, "frames:")
        .ok_or_else(|| err(fl, format!("expected 'Frames: N', found '{}'", excerpt(frames_line))))?
        .parse::<usize>()
        .map_err(|_| err(fl, format!("'Frames:' is not a non-negative integer: '{}'", excerpt(frames_line))))?;
    let (tl, time_line) = next_nonempty(lines, &mut li).ok_or_else(|| err(fl, "truncated MOTION: 'Frame Time:' missing".into()))?;
    let compact: String = time_line.split_whitespace().collect::<Vec<_>>().join(" ");
    let ft_text = header_value(&compact, "frame time:").ok_or_else(|| err(tl, format!("expected 'Frame Time: t', found '{}'", excerpt(time_line))))?;
    let frame_time: f64 = ft_text.parse().map_err(|_| err(tl, format!("'Frame Time:' is not a number: '{}'", excerpt(ft_text))))?;
    if !(frame_time.is_finite() && frame_time > 0.0) {
        return Err(err(tl, format!("'Frame Time:' must be a positive number, found {}", excerpt(ft_text))));
    }
    if num_frames == 0 {
        return Err(err(fl, "zero frames: the file has no motion".into()));
    }
    Ok(MotionHeader { num_frames, frame_time, first_row: li })
}

/// The frame rows after the header, `channel_count` numbers each; returns the values and the number of extra rows ignored.
fn read_frames<E: Fn(usize, String) -> Error>(lines: &[&str], header: &MotionHeader, channel_count: usize, err: &E) -> Result<(Vec<f64>, usize)> {
    let num_frames = header.num_frames;
    let mut li = header.first_row;
    // `Frames:` may be anything: reserve no more rows than the file has lines left
    let mut motion = Vec::with_capacity(num_frames.min(lines.len() - li).saturating_mul(channel_count));
    let mut rows = 0usize;
    let mut extra = 0usize;
    while li < lines.len() {
        let lno = li + 1;
        let l = lines[li].trim();
        li += 1;
        if l.is_empty() {
            continue;
        }
        if rows == num_frames {
            extra += 1;
            continue;
        }
        let before = motion.len();
        for tok in l.split_whitespace() {
            let v: f64 = tok.parse().map_err(|_| err(lno, format!("motion value '{}' is not a number", excerpt(tok))))?;
            if !v.is_finite() {
                return Err(err(lno, format!("motion value '{}' is not finite", excerpt(tok))));
            }
            motion.push(v);
        }
        let n = motion.len() - before;
        if n != channel_count {
            return Err(err(lno, format!("motion row {} has {n} values, the hierarchy declares {channel_count} channels", rows + 1)));
        }
        rows += 1;
    }
    if rows < num_frames {
        return Err(err(lines.len(), format!("truncated motion: 'Frames: {num_frames}' but only {rows} rows")));
    }
    Ok((motion, extra))
}

fn header_value<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    let lower = line.to_ascii_lowercase();
    if !lower.starts_with(key) {
        return None;
    }
    Some(line[key.len()..].trim())
}

fn expect_open<E: Fn(usize, String) -> Error>(t: &mut Tokens, err: &E) -> Result<()> {
    match t.next() {
        Some((_, "{")) => Ok(()),
        Some((l, s)) => Err(err(l, format!("expected '{{', found '{}'", excerpt(s)))),
        None => Err(err(t.last_line, "truncated hierarchy: '{' missing".into())),
    }
}

fn number<E: Fn(usize, String) -> Error>(t: &mut Tokens, what: &str, err: &E) -> Result<f64> {
    match t.next() {
        Some((l, s)) => {
            let v: f64 = s.parse().map_err(|_| err(l, format!("{what}: '{}' is not a number", excerpt(s))))?;
            if !v.is_finite() {
                return Err(err(l, format!("{what}: '{}' is not finite", excerpt(s))));
            }
            Ok(v)
        }
        None => Err(err(t.last_line, format!("truncated hierarchy: {what} missing"))),
    }
}

fn expect_offset<E: Fn(usize, String) -> Error>(t: &mut Tokens, err: &E) -> Result<[f64; 3]> {
    match t.next() {
        Some((_, s)) if s.eq_ignore_ascii_case("OFFSET") => {}
        Some((l, s)) => return Err(err(l, format!("expected OFFSET, found '{}'", excerpt(s)))),
        None => return Err(err(t.last_line, "truncated hierarchy: OFFSET missing".into())),
    }
    Ok([number(t, "OFFSET x", err)?, number(t, "OFFSET y", err)?, number(t, "OFFSET z", err)?])
}

fn parse_channels<E: Fn(usize, String) -> Error>(t: &mut Tokens, line: usize, err: &E) -> Result<Vec<Channel>> {
    let (l, n) = t.next().ok_or_else(|| err(line, "truncated hierarchy: channel count missing".into()))?;
    let n: usize = n.parse().map_err(|_| err(l, format!("channel count '{}' is not an integer", excerpt(n))))?;
    if n > 6 {
        return Err(err(l, format!("{n} channels: at most 6 (3 positions, 3 rotations) are supported")));
    }
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let (l2, s) = t.next().ok_or_else(|| err(l, "truncated hierarchy: channel names missing".into()))?;
        let c = Channel::parse(s).ok_or_else(|| err(l2, format!("unknown channel '{}' (expected e.g. Xposition, Zrotation)", excerpt(s))))?;
        if out.contains(&c) {
            return Err(err(l2, format!("channel '{}' listed twice", excerpt(s))));
        }
        out.push(c);
    }
    let rots = out.iter().filter(|c| matches!(c, Channel::Rotation(_))).count();
    if rots != 0 && rots != 3 {
        return Err(err(l, format!("{rots} rotation channels: a joint needs 0 or 3")));
    }
    Ok(out)
}
