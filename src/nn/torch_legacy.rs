//! PyTorch's legacy (pre-1.6, non-zip) serialization, read without Python: a magic-number
//! pickle, a protocol-version pickle, a system-info pickle, the state-dict pickle (tensors
//! refer to storages by persistent id), the list of storage keys, then each storage in that
//! order as an 8-byte little-endian element count followed by its raw little-endian data.
//!
//! The pickle machine here knows the opcodes such files use (protocol 2) and nothing else: an
//! unknown opcode is an error naming it, never a guess.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Errors of reading a legacy checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum TorchError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: byte {offset}: {reason}")]
    Format { path: PathBuf, offset: usize, reason: String },
}

/// Element type of a storage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    F32,
    F64,
    I64,
}

impl DType {
    fn from_storage(name: &str) -> Option<DType> {
        match name {
            "torch FloatStorage" => Some(DType::F32),
            "torch DoubleStorage" => Some(DType::F64),
            "torch LongStorage" => Some(DType::I64),
            _ => None,
        }
    }

    fn size(&self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F64 | DType::I64 => 8,
        }
    }
}

/// One tensor of the state dict, in file order, with its data as f32.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

#[derive(Debug, Clone)]
enum Object {
    None,
    Int(i64),
    Str(String),
    Tuple(Vec<Object>),
    List(Vec<Object>),
    Dict(Vec<(Object, Object)>),
    Global(String),
    Storage { key: String, dtype: DType },
    Tensor { key: String, dtype: DType, offset: usize, shape: Vec<usize>, stride: Vec<usize> },
    Opaque,
    Mark,
}

struct Machine<'a> {
    bytes: &'a [u8],
    at: usize,
    path: &'a Path,
}

impl<'a> Machine<'a> {
    fn fail(&self, reason: impl Into<String>) -> TorchError {
        TorchError::Format { path: self.path.to_path_buf(), offset: self.at, reason: reason.into() }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], TorchError> {
        let end =
            self.at.checked_add(n).filter(|e| *e <= self.bytes.len()).ok_or_else(|| self.fail("truncated file"))?;
        let slice = &self.bytes[self.at..end];
        self.at = end;
        Ok(slice)
    }

    fn u8(&mut self) -> Result<u8, TorchError> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Result<u16, TorchError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self) -> Result<u32, TorchError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn line(&mut self) -> Result<String, TorchError> {
        let rest = &self.bytes[self.at..];
        let end = rest.iter().position(|b| *b == b'\n').ok_or_else(|| self.fail("unterminated text argument"))?;
        let text = String::from_utf8_lossy(&rest[..end]).into_owned();
        self.at += end + 1;
        Ok(text)
    }

    /// Runs one pickle to its STOP and returns the object it built.
    fn pickle(&mut self) -> Result<Object, TorchError> {
        let mut stack: Vec<Object> = Vec::new();
        let mut memo: BTreeMap<u32, Object> = BTreeMap::new();
        let pop = |stack: &mut Vec<Object>, m: &Machine| stack.pop().ok_or_else(|| m.fail("pickle stack underflow"));
        let pop_mark = |stack: &mut Vec<Object>, m: &Machine| -> Result<Vec<Object>, TorchError> {
            let mark =
                stack.iter().rposition(|o| matches!(o, Object::Mark)).ok_or_else(|| m.fail("no MARK on the stack"))?;
            let items = stack.split_off(mark + 1);
            stack.pop();
            Ok(items)
        };
        loop {
            let opcode = self.u8()?;
            match opcode {
                0x80 => {
                    self.u8()?; // PROTO n
                }
                b'.' => return pop(&mut stack, self),
                b'(' => stack.push(Object::Mark),
                b')' => stack.push(Object::Tuple(Vec::new())),
                b']' => stack.push(Object::List(Vec::new())),
                b'}' => stack.push(Object::Dict(Vec::new())),
                b'N' => stack.push(Object::None),
                0x88 => stack.push(Object::Int(1)),
                0x89 => stack.push(Object::Int(0)),
                b'K' => {
                    let v = self.u8()?;
                    stack.push(Object::Int(v as i64));
                }
                b'M' => {
                    let v = self.u16()?;
                    stack.push(Object::Int(v as i64));
                }
                b'J' => {
                    let v = self.u32()? as i32;
                    stack.push(Object::Int(v as i64));
                }
                0x8a => {
                    // LONG1: little-endian two's complement of n bytes.
                    let n = self.u8()? as usize;
                    let bytes = self.take(n)?;
                    let mut value: i128 = 0;
                    for (i, b) in bytes.iter().enumerate().take(16) {
                        value |= (*b as i128) << (8 * i);
                    }
                    if n > 0 && n < 16 && bytes[n - 1] & 0x80 != 0 {
                        value -= 1i128 << (8 * n);
                    }
                    stack.push(Object::Int(value.clamp(i64::MIN as i128, i64::MAX as i128) as i64));
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let text = String::from_utf8_lossy(self.take(n)?).into_owned();
                    stack.push(Object::Str(text));
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let text = String::from_utf8_lossy(self.take(n)?).into_owned();
                    stack.push(Object::Str(text));
                }
                b'U' => {
                    let n = self.u8()? as usize;
                    let text = String::from_utf8_lossy(self.take(n)?).into_owned();
                    stack.push(Object::Str(text));
                }
                b'T' => {
                    let n = self.u32()? as usize;
                    let text = String::from_utf8_lossy(self.take(n)?).into_owned();
                    stack.push(Object::Str(text));
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    stack.push(Object::Global(format!("{module} {name}")));
                }
                b'q' => {
                    let key = self.u8()? as u32;
                    let top = stack.last().cloned().ok_or_else(|| self.fail("BINPUT on an empty stack"))?;
                    memo.insert(key, top);
                }
                b'r' => {
                    let key = self.u32()?;
                    let top = stack.last().cloned().ok_or_else(|| self.fail("LONG_BINPUT on an empty stack"))?;
                    memo.insert(key, top);
                }
                b'h' => {
                    let key = self.u8()? as u32;
                    stack.push(memo.get(&key).cloned().ok_or_else(|| self.fail(format!("memo {key} unset")))?);
                }
                b'j' => {
                    let key = self.u32()?;
                    stack.push(memo.get(&key).cloned().ok_or_else(|| self.fail(format!("memo {key} unset")))?);
                }
                b't' => {
                    let items = pop_mark(&mut stack, self)?;
                    stack.push(Object::Tuple(items));
                }
                0x85..=0x87 => {
                    let n = (opcode - 0x84) as usize;
                    if stack.len() < n {
                        return Err(self.fail("pickle stack underflow"));
                    }
                    let items = stack.split_off(stack.len() - n);
                    stack.push(Object::Tuple(items));
                }
                b'e' => {
                    let items = pop_mark(&mut stack, self)?;
                    match stack.last_mut() {
                        Some(Object::List(list)) => list.extend(items),
                        _ => return Err(self.fail("APPENDS without a list")),
                    }
                }
                b'a' => {
                    let item = pop(&mut stack, self)?;
                    match stack.last_mut() {
                        Some(Object::List(list)) => list.push(item),
                        _ => return Err(self.fail("APPEND without a list")),
                    }
                }
                b's' => {
                    let value = pop(&mut stack, self)?;
                    let key = pop(&mut stack, self)?;
                    match stack.last_mut() {
                        Some(Object::Dict(dict)) => dict.push((key, value)),
                        Some(Object::Opaque) => {}
                        _ => return Err(self.fail("SETITEM without a dict")),
                    }
                }
                b'u' => {
                    let items = pop_mark(&mut stack, self)?;
                    if items.len() % 2 != 0 {
                        return Err(self.fail("SETITEMS with an odd number of items"));
                    }
                    let mut pairs = Vec::with_capacity(items.len() / 2);
                    let mut it = items.into_iter();
                    while let (Some(k), Some(v)) = (it.next(), it.next()) {
                        pairs.push((k, v));
                    }
                    match stack.last_mut() {
                        Some(Object::Dict(dict)) => dict.extend(pairs),
                        Some(Object::Opaque) => {}
                        _ => return Err(self.fail("SETITEMS without a dict")),
                    }
                }
                b'b' => {
                    pop(&mut stack, self)?; // BUILD: the state of an object we keep as is
                }
                b'Q' => {
                    let pid = pop(&mut stack, self)?;
                    stack.push(self.persistent(pid)?);
                }
                b'R' => {
                    let args = pop(&mut stack, self)?;
                    let callable = pop(&mut stack, self)?;
                    stack.push(self.reduce(callable, args)?);
                }
                other => return Err(self.fail(format!("unsupported pickle opcode 0x{other:02x}"))),
            }
        }
    }

    fn persistent(&self, pid: Object) -> Result<Object, TorchError> {
        let Object::Tuple(items) = pid else {
            return Err(self.fail("persistent id is not a tuple"));
        };
        match items.as_slice() {
            [Object::Str(kind), Object::Global(storage), Object::Str(key), ..] if kind == "storage" => {
                let dtype = DType::from_storage(storage)
                    .ok_or_else(|| self.fail(format!("unsupported storage type {storage}")))?;
                Ok(Object::Storage { key: key.clone(), dtype })
            }
            _ => Err(self.fail("persistent id is not ('storage', type, key, ...)")),
        }
    }

    fn reduce(&self, callable: Object, args: Object) -> Result<Object, TorchError> {
        let Object::Global(name) = &callable else {
            return Ok(Object::Opaque);
        };
        match name.as_str() {
            "collections OrderedDict" => Ok(Object::Dict(Vec::new())),
            "torch._utils _rebuild_tensor_v2" | "torch._utils _rebuild_tensor" => {
                let Object::Tuple(items) = args else {
                    return Err(self.fail("tensor arguments are not a tuple"));
                };
                let ints = |o: &Object| -> Option<Vec<usize>> {
                    match o {
                        Object::Tuple(v) => v
                            .iter()
                            .map(|x| if let Object::Int(i) = x { usize::try_from(*i).ok() } else { None })
                            .collect(),
                        _ => None,
                    }
                };
                match items.as_slice() {
                    [Object::Storage { key, dtype }, Object::Int(offset), size, stride, ..] => Ok(Object::Tensor {
                        key: key.clone(),
                        dtype: *dtype,
                        offset: usize::try_from(*offset).map_err(|_| self.fail("negative storage offset"))?,
                        shape: ints(size).ok_or_else(|| self.fail("tensor size is not a tuple of ints"))?,
                        stride: ints(stride).ok_or_else(|| self.fail("tensor stride is not a tuple of ints"))?,
                    }),
                    _ => Err(self.fail("unexpected tensor arguments")),
                }
            }
            _ => Ok(Object::Opaque),
        }
    }
}

/// Reads every tensor of a legacy state-dict checkpoint, in file order, as f32.
///
/// # Errors
/// Unreadable file; not a legacy checkpoint; truncated; an opcode or layout this reader does
/// not know.
pub fn read_state_dict(path: &Path) -> Result<Vec<NamedTensor>, TorchError> {
    let bytes = std::fs::read(path).map_err(|source| TorchError::Io { path: path.to_path_buf(), source })?;
    parse_state_dict(&bytes, path)
}

/// As [`read_state_dict`], from bytes (`path` names them in errors).
///
/// # Errors
/// As [`read_state_dict`].
pub fn parse_state_dict(bytes: &[u8], path: &Path) -> Result<Vec<NamedTensor>, TorchError> {
    if bytes.starts_with(b"PK") {
        return Err(TorchError::Format {
            path: path.to_path_buf(),
            offset: 0,
            reason: "a zip-format checkpoint (PyTorch >= 1.6); this reader is for the legacy format".into(),
        });
    }
    // The magic number 0x1950a86a20f9469cfc6c as a protocol-2 LONG1.
    const MAGIC: [u8; 14] = [0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];
    let mut m = Machine { bytes, at: 0, path };
    if !bytes.starts_with(&MAGIC) {
        return Err(m.fail("no PyTorch legacy magic number"));
    }
    m.pickle()?; // magic number
    m.pickle()?; // protocol version
    m.pickle()?; // system info
    let Object::Dict(entries) = m.pickle()? else {
        return Err(m.fail("the checkpoint is not a state dict"));
    };
    let Object::List(keys) = m.pickle()? else {
        return Err(m.fail("no storage key list"));
    };
    let mut dtypes: BTreeMap<String, DType> = BTreeMap::new();
    let mut tensors = Vec::new();
    for (name, value) in entries {
        if let (Object::Str(name), Object::Tensor { key, dtype, offset, shape, stride }) = (name, value) {
            dtypes.insert(key.clone(), dtype);
            tensors.push((name, key, offset, shape, stride));
        }
    }
    let mut storages: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    for key in &keys {
        let Object::Str(key) = key else {
            return Err(m.fail("storage key is not a string"));
        };
        let header = m.take(8)?;
        let count = u64::from_le_bytes([
            header[0], header[1], header[2], header[3], header[4], header[5], header[6], header[7],
        ]);
        let dtype = dtypes.get(key).copied().ok_or_else(|| m.fail(format!("storage {key} belongs to no tensor")))?;
        let length = usize::try_from(count)
            .ok()
            .and_then(|c| c.checked_mul(dtype.size()))
            .ok_or_else(|| m.fail("storage too large"))?;
        let raw = m.take(length)?;
        let eight = |c: &[u8]| [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]];
        let values: Vec<f32> = match dtype {
            DType::F32 => raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            DType::F64 => raw.chunks_exact(8).map(|c| f64::from_le_bytes(eight(c)) as f32).collect(),
            DType::I64 => raw.chunks_exact(8).map(|c| i64::from_le_bytes(eight(c)) as f32).collect(),
        };
        storages.insert(key.clone(), values);
    }
    tensors
        .into_iter()
        .map(|(name, key, offset, shape, stride)| {
            let storage = storages.get(&key).ok_or_else(|| m.fail(format!("{name}: storage {key} missing")))?;
            let numel: usize = shape.iter().product();
            // Row-major strides of the shape; other layouts are gathered element by element.
            let mut contiguous = vec![1usize; shape.len()];
            for i in (0..shape.len().saturating_sub(1)).rev() {
                contiguous[i] = contiguous[i + 1] * shape[i + 1];
            }
            let data = if stride == contiguous || numel <= 1 {
                storage.get(offset..offset + numel).map(<[f32]>::to_vec)
            } else {
                (0..numel)
                    .map(|flat| {
                        let mut rest = flat;
                        let mut index = offset;
                        for (dim, size) in shape.iter().enumerate().rev() {
                            index += (rest % size) * stride[dim];
                            rest /= size;
                        }
                        storage.get(index).copied()
                    })
                    .collect()
            };
            let data = data.ok_or_else(|| m.fail(format!("{name}: data beyond its storage")))?;
            Ok(NamedTensor { name, shape, data })
        })
        .collect()
}
