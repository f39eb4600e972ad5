//! The `torch.save` containers (issue 20): reading the zip format of PyTorch ≥ 1.6 and the
//! legacy stream of older releases (the published SfMLearner checkpoints), and writing the zip
//! format that `torch.load` reads (`archive/data.pkl` as a protocol-2 pickle whose tensors are
//! `torch._utils._rebuild_tensor_v2` over persistent-id storages, `archive/data/<key>` raw
//! little-endian bytes, `archive/version`).

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Cursor, Read, Seek, Write};
use std::path::Path;

use super::unpickle::{unpickle, StorageDtype, StorageRef, TensorRef, Value};
use super::{Result, TorchError, TorchTensor};

/// Which container a checkpoint came in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PthFormat {
    /// The zip archive of PyTorch ≥ 1.6.
    Zip,
    /// The legacy stream of pickles followed by raw storages.
    Legacy,
}

/// The tensors of a `torch.save`d state dict (bare, or under `state_dict`).
#[derive(Debug, Clone)]
pub struct PthCheckpoint {
    /// Name → tensor, in the file's order.
    pub tensors: Vec<(String, TorchTensor)>,
    /// The `epoch` stored beside the state dict, when there is one.
    pub epoch: Option<i64>,
    /// The container.
    pub format: PthFormat,
}

/// The first pickle of a legacy file: this 77-bit number, little-endian.
const LEGACY_MAGIC: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];
/// The legacy stream's protocol version.
const LEGACY_PROTOCOL: i64 = 1001;

fn format_err(path: &Path, msg: impl Into<String>) -> TorchError {
    TorchError::Format {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

fn pickle_err(path: &Path) -> impl FnOnce(super::PickleError) -> TorchError + '_ {
    move |source| TorchError::Pickle {
        path: path.to_path_buf(),
        source,
    }
}

/// Reads the state dict of a `torch.save` file (zip or legacy), checking every size it claims.
pub fn read_pth(path: &Path) -> Result<PthCheckpoint> {
    let io = |source| TorchError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = File::open(path).map_err(io)?;
    let file_len = file.metadata().map_err(io)?.len();
    let mut head = [0u8; 4];
    let n = (&mut file).take(4).read(&mut head).map_err(io)?;
    file.rewind().map_err(io)?;
    match head {
        [b'P', b'K', 3, 4] if n == 4 => read_zip(path, file, file_len),
        [0x80, _, _, _] if n >= 2 => read_legacy(path, BufReader::new(file), file_len),
        _ => Err(format_err(
            path,
            "not a PyTorch checkpoint (neither torch's zip archive nor a legacy pickle stream)",
        )),
    }
}

/// Reads exactly `n` bytes, failing (without allocating `n` up front) when fewer are there.
fn read_exact_grown<R: Read>(r: &mut R, n: u64) -> std::io::Result<Option<Vec<u8>>> {
    let mut buf = Vec::new();
    r.take(n).read_to_end(&mut buf)?;
    Ok((buf.len() as u64 == n).then_some(buf))
}

fn read_zip(path: &Path, file: File, file_len: u64) -> Result<PthCheckpoint> {
    let mut zip = zip::ZipArchive::new(BufReader::new(file))
        .map_err(|e| format_err(path, format!("not a readable zip archive: {e}")))?;
    let pkl: Vec<String> = zip
        .file_names()
        .filter_map(|n| n.ok().map(|n| n.into_owned()))
        .filter(|n| n.ends_with("/data.pkl") && n.matches('/').count() == 1)
        .collect();
    let [pkl] = pkl.as_slice() else {
        return Err(format_err(
            path,
            format!(
                "expected one <archive>/data.pkl in the zip, found {}",
                pkl.len()
            ),
        ));
    };
    let prefix = pkl.trim_end_matches("data.pkl").to_string();
    let root = {
        let mut entry = zip
            .by_name(pkl)
            .map_err(|e| format_err(path, format!("{pkl}: {e}")))?;
        unpickle(&mut entry).map_err(pickle_err(path))?
    };
    let (refs, epoch) = state_dict_of(path, root)?;
    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    let mut tensors = Vec::with_capacity(refs.len());
    for (name, t) in refs {
        if !storages.contains_key(&t.storage.key) {
            let record = format!("{prefix}data/{}", t.storage.key);
            let bytes = storage_bytes(path, &t.storage, file_len)?;
            let mut entry = zip
                .by_name(&record)
                .map_err(|e| format_err(path, format!("{record}: {e}")))?;
            if entry.size() != bytes {
                return Err(format_err(
                    path,
                    format!(
                        "{record} holds {} bytes but the pickle claims {} elements ({bytes} bytes)",
                        entry.size(),
                        t.storage.numel
                    ),
                ));
            }
            let data = read_exact_grown(&mut entry, bytes)
                .map_err(|e| format_err(path, format!("{record}: {e}")))?
                .ok_or_else(|| format_err(path, format!("{record}: truncated")))?;
            storages.insert(t.storage.key.clone(), data);
        }
        let data = &storages[&t.storage.key];
        tensors.push((name.clone(), materialise(path, &name, &t, data)?));
    }
    Ok(PthCheckpoint {
        tensors,
        epoch,
        format: PthFormat::Zip,
    })
}

/// The byte length a storage claims, refused when the file could not hold it.
fn storage_bytes(path: &Path, s: &StorageRef, file_len: u64) -> Result<u64> {
    s.numel
        .checked_mul(s.dtype.size())
        .filter(|&b| b <= file_len)
        .ok_or_else(|| {
            format_err(
                path,
                format!(
                    "storage {} claims {} elements, more than the {file_len}-byte file holds",
                    s.key, s.numel
                ),
            )
        })
}

fn read_legacy<R: Read>(path: &Path, mut r: R, file_len: u64) -> Result<PthCheckpoint> {
    let magic = unpickle(&mut r).map_err(pickle_err(path))?;
    if magic != Value::BigInt(LEGACY_MAGIC.to_vec()) {
        return Err(format_err(
            path,
            "a pickle but not a torch.save file (no legacy magic number)",
        ));
    }
    let proto = unpickle(&mut r).map_err(pickle_err(path))?;
    if proto != Value::Int(LEGACY_PROTOCOL) {
        return Err(format_err(
            path,
            format!("legacy protocol {proto:?} (this reader knows {LEGACY_PROTOCOL})"),
        ));
    }
    if let Value::Dict(info) = unpickle(&mut r).map_err(pickle_err(path))? {
        let big_endian = info
            .iter()
            .any(|(k, v)| k.as_str() == Some("little_endian") && *v == Value::Bool(false));
        if big_endian {
            return Err(format_err(path, "saved on a big-endian machine"));
        }
    }
    let root = unpickle(&mut r).map_err(pickle_err(path))?;
    let keys = match unpickle(&mut r).map_err(pickle_err(path))? {
        Value::List(keys) => keys
            .iter()
            .map(|k| k.as_str().map(str::to_string))
            .collect::<Option<Vec<_>>>(),
        _ => None,
    }
    .ok_or_else(|| format_err(path, "the legacy storage key list is not a list of strings"))?;
    let (refs, epoch) = state_dict_of(path, root)?;
    let wanted: HashMap<&str, &StorageRef> = refs
        .iter()
        .map(|(_, t)| (t.storage.key.as_str(), &t.storage))
        .collect();
    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    for key in &keys {
        let head = read_exact_grown(&mut r, 8)
            .ok()
            .flatten()
            .ok_or_else(|| format_err(path, format!("truncated before storage {key}")))?;
        let numel = u64::from_le_bytes(head.try_into().unwrap_or([0; 8]));
        let Some(s) = wanted.get(key.as_str()) else {
            return Err(format_err(
                path,
                format!("storage {key} is not used by any tensor"),
            ));
        };
        if numel != s.numel {
            return Err(format_err(
                path,
                format!(
                    "storage {key} holds {numel} elements, the pickle claims {}",
                    s.numel
                ),
            ));
        }
        let bytes = storage_bytes(path, s, file_len)?;
        let data = read_exact_grown(&mut r, bytes)
            .ok()
            .flatten()
            .ok_or_else(|| format_err(path, format!("storage {key} is truncated")))?;
        storages.insert(key.clone(), data);
    }
    let mut tensors = Vec::with_capacity(refs.len());
    for (name, t) in refs {
        let data = storages.get(&t.storage.key).ok_or_else(|| {
            format_err(
                path,
                format!("tensor {name}: storage {} is missing", t.storage.key),
            )
        })?;
        tensors.push((name.clone(), materialise(path, &name, &t, data)?));
    }
    Ok(PthCheckpoint {
        tensors,
        epoch,
        format: PthFormat::Legacy,
    })
}

type StateRefs = (Vec<(String, TensorRef)>, Option<i64>);

/// The tensors of the state dict (the top-level dict's `state_dict`, or the dict itself) and
/// the `epoch` beside it; a `module.` prefix on every name (nn.DataParallel) is dropped.
fn state_dict_of(path: &Path, root: Value) -> Result<StateRefs> {
    let Value::Dict(top) = root else {
        return Err(format_err(path, "the checkpoint is not a dict"));
    };
    let mut epoch = None;
    let mut state = None;
    for (k, v) in &top {
        match (k.as_str(), v) {
            (Some("epoch"), Value::Int(e)) => epoch = Some(*e),
            (Some("state_dict"), Value::Dict(d)) => state = Some(d.clone()),
            _ => {}
        }
    }
    let entries = state.unwrap_or(top);
    let mut refs = Vec::with_capacity(entries.len());
    for (k, v) in entries {
        let Some(name) = k.as_str() else {
            return Err(format_err(
                path,
                format!("a state dict key {k:?} is not a string"),
            ));
        };
        match v {
            Value::Tensor(t) => refs.push((name.to_string(), t)),
            other => {
                return Err(format_err(
                    path,
                    format!("state dict entry `{name}` is not a tensor but {other:?}"),
                ))
            }
        }
    }
    if refs.is_empty() {
        return Err(format_err(path, "the state dict holds no tensors"));
    }
    if refs.iter().all(|(n, _)| n.starts_with("module.")) {
        for (n, _) in &mut refs {
            n.drain(.."module.".len());
        }
    }
    Ok((refs, epoch))
}

/// A contiguous tensor view of `data` (the storage's bytes) as f32.
fn materialise(path: &Path, name: &str, t: &TensorRef, data: &[u8]) -> Result<TorchTensor> {
    let bad = |msg: String| format_err(path, format!("tensor {name}: {msg}"));
    if t.shape.len() != t.stride.len() {
        return Err(bad("size and stride differ in length".into()));
    }
    let numel = t
        .shape
        .iter()
        .try_fold(1u64, |a, &d| a.checked_mul(d as u64))
        .ok_or_else(|| bad("size overflows".into()))?;
    let mut expect = 1usize;
    for (&d, &s) in t.shape.iter().zip(&t.stride).rev() {
        if d > 1 && s != expect {
            return Err(bad(format!(
                "not contiguous (size {:?}, stride {:?})",
                t.shape, t.stride
            )));
        }
        expect = expect.saturating_mul(d);
    }
    let end = t
        .offset
        .checked_add(numel)
        .filter(|&e| e <= t.storage.numel);
    let Some(end) = end else {
        return Err(bad(format!(
            "elements {}..{} lie outside its storage of {}",
            t.offset,
            t.offset.saturating_add(numel),
            t.storage.numel
        )));
    };
    let sz = t.storage.dtype.size() as usize;
    let bytes = &data[t.offset as usize * sz..end as usize * sz];
    let values = match t.storage.dtype {
        StorageDtype::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        StorageDtype::F64 => bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
            .collect(),
        StorageDtype::I64 => bytes
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
            .collect(),
        StorageDtype::F16 => bytes
            .chunks_exact(2)
            .map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]])))
            .collect(),
    };
    Ok(TorchTensor {
        shape: t.shape.clone(),
        data: values,
    })
}

/// IEEE half → single precision.
fn f16_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = ((h >> 10) & 0x1f) as i32;
    let frac = (h & 0x3ff) as f32;
    sign * match exp {
        0 => frac * 2f32.powi(-24),
        31 if frac == 0.0 => f32::INFINITY,
        31 => f32::NAN,
        e => (1.0 + frac / 1024.0) * 2f32.powi(e - 15),
    }
}

/// A protocol-2 pickle writer for the one shape `write_pth` needs.
struct Pickler(Vec<u8>);

impl Pickler {
    fn str(&mut self, s: &str) {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
    }

    fn int(&mut self, v: i64) {
        match i32::try_from(v) {
            Ok(i) => {
                self.0.push(b'J');
                self.0.extend(i.to_le_bytes());
            }
            Err(_) => {
                self.0.extend([0x8a, 8]);
                self.0.extend(v.to_le_bytes());
            }
        }
    }

    fn global(&mut self, module: &str, name: &str) {
        self.0.push(b'c');
        self.0.extend(format!("{module}\n{name}\n").as_bytes());
    }

    fn int_tuple(&mut self, v: &[usize]) {
        self.0.push(b'(');
        for &d in v {
            self.int(d as i64);
        }
        self.0.push(b't');
    }

    fn empty_ordered_dict(&mut self) {
        self.global("collections", "OrderedDict");
        self.0.extend(b")R");
    }

    /// `_rebuild_tensor_v2(storage key, 0, shape, row-major stride, False, OrderedDict())`.
    fn tensor(&mut self, key: &str, shape: &[usize]) {
        let numel: usize = shape.iter().product();
        let mut stride = vec![1usize; shape.len()];
        for i in (0..shape.len().saturating_sub(1)).rev() {
            stride[i] = stride[i + 1] * shape[i + 1];
        }
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.0.push(b'(');
        self.0.push(b'(');
        self.str("storage");
        self.global("torch", "FloatStorage");
        self.str(key);
        self.str("cpu");
        self.int(numel as i64);
        self.0.extend(b"tQ");
        self.int(0);
        self.int_tuple(shape);
        self.int_tuple(&stride);
        self.0.push(0x89);
        self.empty_ordered_dict();
        self.0.extend(b"tR");
    }
}

/// The protocol-2 pickle of `{'epoch': epoch, 'state_dict': OrderedDict(name → tensor)}`,
/// tensor `i` stored under key `i`.
fn state_dict_pickle(tensors: &[(String, TorchTensor)], epoch: i64) -> Vec<u8> {
    let mut p = Pickler(vec![0x80, 2, b'}', b'(']);
    p.str("epoch");
    p.int(epoch);
    p.str("state_dict");
    p.empty_ordered_dict();
    p.0.push(b'(');
    for (i, (name, t)) in tensors.iter().enumerate() {
        p.str(name);
        p.tensor(&i.to_string(), &t.shape);
    }
    p.0.extend(b"uu.");
    p.0
}

/// torch's zip layout around a pickle and its storages' raw bytes.
fn zip_archive(pickle: &[u8], storages: &[(String, Vec<u8>)]) -> std::io::Result<Vec<u8>> {
    let to_io = |e: zip::result::ZipError| std::io::Error::other(e.to_string());
    let mut zip = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let stored =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    // torch's own writer aligns records to 64 bytes (so they can be memory-mapped).
    let aligned = stored.with_alignment(64);
    zip.start_file("archive/data.pkl", stored).map_err(to_io)?;
    zip.write_all(pickle)?;
    zip.start_file("archive/byteorder", stored).map_err(to_io)?;
    zip.write_all(b"little")?;
    for (key, raw) in storages {
        zip.start_file(format!("archive/data/{key}"), aligned)
            .map_err(to_io)?;
        zip.write_all(raw)?;
    }
    zip.start_file("archive/version", stored).map_err(to_io)?;
    zip.write_all(b"3\n")?;
    Ok(zip.finish().map_err(to_io)?.into_inner())
}

/// The bytes of a zip-format `torch.save({'epoch': epoch, 'state_dict': OrderedDict(...)})`,
/// which `torch.load` (also with `weights_only=True`) reads.
pub fn write_pth(tensors: &[(String, TorchTensor)], epoch: i64) -> std::io::Result<Vec<u8>> {
    let storages: Vec<(String, Vec<u8>)> = tensors
        .iter()
        .enumerate()
        .map(|(i, (_, t))| {
            let raw = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
            (i.to_string(), raw)
        })
        .collect();
    zip_archive(&state_dict_pickle(tensors, epoch), &storages)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tensors() -> Vec<(String, TorchTensor)> {
        vec![
            (
                "conv1.0.weight".into(),
                TorchTensor {
                    shape: vec![2, 1, 1, 3],
                    data: vec![1.0, -2.0, 3.5, 0.25, 5.0, -6.0],
                },
            ),
            (
                "conv1.0.bias".into(),
                TorchTensor {
                    shape: vec![2],
                    data: vec![0.5, -0.5],
                },
            ),
        ]
    }

    #[test]
    fn written_zip_reads_back_identically() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.pth.tar");
        std::fs::write(&p, write_pth(&tensors(), 12).unwrap()).unwrap();
        let ck = read_pth(&p).unwrap();
        assert_eq!(ck.tensors, tensors());
        assert_eq!((ck.epoch, ck.format), (Some(12), PthFormat::Zip));
    }

    #[test]
    fn truncated_and_oversized_files_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let bytes = write_pth(&tensors(), 1).unwrap();
        let p = dir.path().join("cut.pth");
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let e = read_pth(&p).unwrap_err();
        assert!(matches!(e, TorchError::Format { .. }), "{e}");
        assert!(e.to_string().contains("cut.pth"), "{e}");
        // A storage claiming 2^31 elements: refused from the sizes, nothing allocated.
        let t = vec![(
            "w".to_string(),
            TorchTensor {
                shape: vec![i32::MAX as usize],
                data: vec![],
            },
        )];
        let big = zip_archive(&state_dict_pickle(&t, 0), &[("0".into(), vec![0; 8])]).unwrap();
        let p = dir.path().join("big.pth");
        std::fs::write(&p, &big).unwrap();
        let e = read_pth(&p).unwrap_err().to_string();
        assert!(
            e.contains("big.pth") && e.contains("claims 2147483647 elements"),
            "{e}"
        );
        // A storage record shorter than its claim.
        let t = vec![(
            "w".to_string(),
            TorchTensor {
                shape: vec![4],
                data: vec![],
            },
        )];
        let short = zip_archive(&state_dict_pickle(&t, 0), &[("0".into(), vec![0; 8])]).unwrap();
        std::fs::write(&p, &short).unwrap();
        let e = read_pth(&p).unwrap_err().to_string();
        assert!(e.contains("archive/data/0 holds 8 bytes"), "{e}");
        // A tensor naming os.system inside an otherwise valid archive.
        let evil = b"\x80\x02cposix\nsystem\nX\x02\x00\x00\x00id\x85R.";
        std::fs::write(&p, zip_archive(evil, &[]).unwrap()).unwrap();
        let e = read_pth(&p).unwrap_err();
        assert!(matches!(e, TorchError::Pickle { .. }), "{e}");
        assert!(e.to_string().contains("`posix.system`"), "{e}");
        let p = dir.path().join("text.pth");
        std::fs::write(&p, b"hello").unwrap();
        let e = read_pth(&p).unwrap_err().to_string();
        assert!(e.contains("not a PyTorch checkpoint"), "{e}");
    }

    #[test]
    fn half_precision_converts() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x3555), 0.333_251_95);
    }
}
