//! File output helpers shared by every command: atomic writes (temp file + rename) and `.npy` I/O with
//! shape checks that name the file.

use crate::error::{Error, Result};
use ndarray::ArrayD;
use ndarray_npy::{ReadNpyExt, WriteNpyExt};
use std::io::Write;
use std::path::{Path, PathBuf};

fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

/// Write `bytes` to `path` via a temporary file in the same directory and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
    }
    let tmp = temp_path(path);
    let res = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_data().ok();
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}

/// Serialise an array as `.npy` and write it atomically.
pub fn write_npy<A, S, D>(path: &Path, arr: &ndarray::ArrayBase<S, D>) -> Result<()>
where
    A: ndarray_npy::WritableElement,
    S: ndarray::Data<Elem = A>,
    D: ndarray::Dimension,
{
    let mut buf = Vec::new();
    arr.write_npy(&mut buf).map_err(|e| Error::file(path, format!("cannot encode npy: {e}")))?;
    write_atomic(path, &buf)
}

/// Refuse an `.npy` whose header promises more data than the file holds, before a reader allocates room
/// for it (a corrupted shape of `(10^12, ...)` must be an error, not an out-of-memory abort).
fn check_npy_size(path: &Path, bytes: &[u8]) -> Result<()> {
    if bytes.len() < 10 || !bytes.starts_with(b"\x93NUMPY") {
        return Ok(()); // the reader says what is wrong
    }
    let header_end = match bytes[6] {
        1 => 10 + u16::from_le_bytes([bytes[8], bytes[9]]) as usize,
        2 | 3 if bytes.len() >= 12 => 12 + u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
        _ => return Ok(()),
    };
    if header_end > bytes.len() {
        return Err(Error::file(path, format!("truncated .npy: its header needs {header_end} bytes, the file has {}", bytes.len())));
    }
    let mut rest = bytes;
    let Ok(h) = ndarray_npy::npy::header::Header::from_reader(&mut rest) else { return Ok(()) };
    // `'<f4'` -> 4 bytes per element; other descriptors are refused by the reader before it allocates
    let descr = h.type_descriptor.to_string();
    let item: Option<usize> = descr.trim_matches(['\'', '"']).trim_start_matches(['<', '>', '|', '=']).get(1..).and_then(|n| n.parse().ok());
    let Some(item) = item else { return Ok(()) };
    let need = h.shape.iter().try_fold(item, |a, &d| a.checked_mul(d));
    match need {
        Some(n) if n <= rest.len() => Ok(()),
        _ => Err(Error::file(
            path,
            format!(
                "truncated or corrupted .npy: shape {:?} of {} needs {} bytes of data, the file has {}",
                h.shape,
                crate::error::excerpt(&descr, 20),
                need.map(|n| n.to_string()).unwrap_or_else(|| "more than 2^64".into()),
                rest.len()
            ),
        )),
    }
}

fn read_npy_bytes(path: &Path) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    check_npy_size(path, &bytes)?;
    Ok(bytes)
}

/// Read an f32 `.npy` of any rank (f64 files are converted).
pub fn read_npy_f32(path: &Path) -> Result<ArrayD<f32>> {
    let bytes = read_npy_bytes(path)?;
    if let Ok(a) = ArrayD::<f32>::read_npy(&bytes[..]) {
        return Ok(a);
    }
    match ArrayD::<f64>::read_npy(&bytes[..]) {
        Ok(a) => Ok(a.mapv(|v| v as f32)),
        Err(e) => Err(Error::codec(path, "not a float32/float64 npy array", e)),
    }
}

/// Read an f64 `.npy` of any rank (f32 files are converted).
pub fn read_npy_f64(path: &Path) -> Result<ArrayD<f64>> {
    let bytes = read_npy_bytes(path)?;
    if let Ok(a) = ArrayD::<f64>::read_npy(&bytes[..]) {
        return Ok(a);
    }
    match ArrayD::<f32>::read_npy(&bytes[..]) {
        Ok(a) => Ok(a.mapv(|v| v as f64)),
        Err(e) => Err(Error::codec(path, "not a float32/float64 npy array", e)),
    }
}

/// Read an integer `.npy` (int64 or int32).
pub fn read_npy_i64(path: &Path) -> Result<ArrayD<i64>> {
    let bytes = read_npy_bytes(path)?;
    if let Ok(a) = ArrayD::<i64>::read_npy(&bytes[..]) {
        return Ok(a);
    }
    match ArrayD::<i32>::read_npy(&bytes[..]) {
        Ok(a) => Ok(a.mapv(|v| v as i64)),
        Err(e) => Err(Error::codec(path, "not an int64/int32 npy array", e)),
    }
}

/// Check an array's shape against an expectation (`None` = any size on that axis).
pub fn check_shape(path: &Path, shape: &[usize], expected: &[Option<usize>], what: &str) -> Result<()> {
    let ok = shape.len() == expected.len() && shape.iter().zip(expected).all(|(s, e)| e.is_none_or(|e| e == *s));
    if ok {
        return Ok(());
    }
    let exp: Vec<String> = expected.iter().map(|e| e.map(|v| v.to_string()).unwrap_or("_".into())).collect();
    Err(Error::file(path, format!("{what}: expected shape ({}), found {:?}", exp.join(", "), shape)))
}

/// Reject weights (or optimizer moments) holding NaN / inf, with the file's and the tensor's name.
pub fn check_finite_tensors<'a>(path: &Path, tensors: impl Iterator<Item = (&'a str, &'a candle_core::Tensor)>) -> Result<()> {
    for (name, t) in tensors {
        let v = t
            .to_dtype(candle_core::DType::F32)
            .and_then(|x| x.flatten_all())
            .and_then(|x| x.to_vec1::<f32>())
            .map_err(|e| Error::compute(format!("{}: reading tensor {name}", path.display()), e))?;
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(Error::file(path, format!("tensor {} holds a non-finite value ({}) at flat index {i}: corrupted checkpoint", crate::error::excerpt(name, 80), v[i])));
        }
    }
    Ok(())
}

/// Reject NaN / inf with the file's name.
pub fn check_finite(path: &Path, data: &[f32]) -> Result<()> {
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(Error::file(path, format!("non-finite value {} at flat index {i}", data[i])));
    }
    Ok(())
}

/// A command's output files, written into a hidden staging folder inside the output folder and moved into
/// it only when all of them are complete ([`Staging::commit`]): a command that fails half-way leaves
/// nothing behind (the staging folder is removed when dropped, and the output folder too if this created
/// it and it is still empty).
pub struct Staging {
    out: PathBuf,
    dir: PathBuf,
    created_out: bool,
}

impl Staging {
    pub fn new(out: &Path) -> Result<Staging> {
        static COUNTER: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        if out.exists() && !out.is_dir() {
            return Err(Error::file(out, "the output folder is an existing file"));
        }
        let created_out = !out.exists();
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = out.join(format!(".anytop-staging-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        Ok(Staging { out: out.to_path_buf(), dir, created_out })
    }

    /// Where to write the files.
    pub fn path(&self) -> &Path {
        &self.dir
    }

    /// The final path of a file written as `staged` (a file in [`Staging::path`]).
    pub fn final_path(&self, staged: &Path) -> PathBuf {
        match staged.strip_prefix(&self.dir) {
            Ok(rel) => self.out.join(rel),
            Err(_) => staged.to_path_buf(),
        }
    }

    /// Move every staged file into the output folder (files in staged subfolders into the same subfolders
    /// there); returns their final paths, in the order given.
    pub fn commit(mut self, staged: &[PathBuf]) -> Result<Vec<PathBuf>> {
        self.created_out = false;
        let mut done = Vec::with_capacity(staged.len());
        for f in staged {
            let to = self.final_path(f);
            if let Some(parent) = to.parent() {
                std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
            }
            std::fs::rename(f, &to).map_err(|e| Error::io(&to, e))?;
            done.push(to);
        }
        Ok(done)
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
        if self.created_out {
            // only removes an empty folder: nothing was committed
            let _ = std::fs::remove_dir(&self.out);
        }
    }
}
