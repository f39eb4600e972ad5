//! A restricted pickle reader for `torch.save` files (issue 20): it understands the opcodes of
//! protocols 2–4 that tensors, dicts, lists and tuples need, resolves only the allow-listed
//! globals of [`Global`], and bounds the work a file can ask for (bytes, objects, nesting).
//!
//! Unlike Python's `pickle` it never imports or calls anything: a `GLOBAL` outside the list is
//! an error at the byte where it appears, so a `__reduce__` payload naming `os.system` is
//! refused before any argument is read.

use std::io::Read;

/// Most bytes one pickle may span (the tensors themselves live outside it).
pub const MAX_PICKLE_BYTES: u64 = 64 << 20;
/// Most objects the pickle may create, counting every copy a memo fetch makes.
pub const MAX_OBJECTS: u64 = 4_000_000;
/// Deepest nesting of containers (a state dict needs 4).
pub const MAX_DEPTH: u32 = 64;

/// Why a pickle was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PickleError {
    /// The stream ended inside an opcode or before `STOP`.
    #[error("truncated pickle: the data ends at byte {offset} before the pickle is complete")]
    Truncated {
        /// Bytes read when it ended.
        offset: u64,
    },
    /// A global outside the allow-list.
    #[error(
        "refusing pickle global `{module}.{name}` at byte {offset}: a checkpoint is data, not \
         code (only tensors, their storages and plain containers are read)"
    )]
    Refused {
        /// The module the pickle names.
        module: String,
        /// The attribute it names.
        name: String,
        /// Where the opcode is.
        offset: u64,
    },
    /// An opcode this reader does not implement.
    #[error("unsupported pickle opcode 0x{opcode:02x} at byte {offset}")]
    Opcode {
        /// The opcode byte.
        opcode: u8,
        /// Where it is.
        offset: u64,
    },
    /// The opcodes are valid but do not make a checkpoint (wrong argument types, empty stack).
    #[error("malformed pickle at byte {offset}: {msg}")]
    Malformed {
        /// Where the offending opcode is.
        offset: u64,
        /// What is wrong.
        msg: String,
    },
    /// The pickle asks for more than [`MAX_PICKLE_BYTES`], [`MAX_OBJECTS`] or [`MAX_DEPTH`].
    #[error("pickle over a limit at byte {offset}: {msg}")]
    Limit {
        /// Where the limit was reached.
        offset: u64,
        /// Which limit.
        msg: String,
    },
}

/// The element type of a storage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StorageDtype {
    /// `torch.FloatStorage`.
    F32,
    /// `torch.DoubleStorage`.
    F64,
    /// `torch.HalfStorage`.
    F16,
    /// `torch.LongStorage` (BatchNorm's `num_batches_tracked`).
    I64,
}

impl StorageDtype {
    /// Bytes per element.
    pub fn size(self) -> u64 {
        match self {
            StorageDtype::F32 => 4,
            StorageDtype::F64 | StorageDtype::I64 => 8,
            StorageDtype::F16 => 2,
        }
    }
}

/// The only globals a checkpoint may name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Global {
    /// `collections.OrderedDict` (a state dict).
    OrderedDict,
    /// `torch._utils._rebuild_tensor_v2` (every tensor since PyTorch 0.4).
    RebuildTensorV2,
    /// `torch._utils._rebuild_tensor` (PyTorch before 0.4).
    RebuildTensor,
    /// `torch._utils._rebuild_parameter` (an `nn.Parameter` saved directly).
    RebuildParameter,
    /// `torch.FloatStorage` and its siblings.
    Storage(StorageDtype),
}

impl Global {
    /// The allow-listed global `module.name`, if it is one.
    fn resolve(module: &str, name: &str) -> Option<Global> {
        Some(match (module, name) {
            ("collections", "OrderedDict") => Global::OrderedDict,
            ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
            ("torch._utils", "_rebuild_tensor") => Global::RebuildTensor,
            ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
            ("torch", "FloatStorage") => Global::Storage(StorageDtype::F32),
            ("torch", "DoubleStorage") => Global::Storage(StorageDtype::F64),
            ("torch", "HalfStorage") => Global::Storage(StorageDtype::F16),
            ("torch", "LongStorage") => Global::Storage(StorageDtype::I64),
            _ => return None,
        })
    }
}

/// A storage the pickle refers to by persistent id: its bytes live outside the pickle.
#[derive(Debug, Clone, PartialEq)]
pub struct StorageRef {
    /// The record key (`archive/data/<key>` in a zip, the legacy stream's key).
    pub key: String,
    /// Element type.
    pub dtype: StorageDtype,
    /// Elements the storage holds.
    pub numel: u64,
}

/// A tensor view of a storage.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorRef {
    /// The storage.
    pub storage: StorageRef,
    /// Offset of the first element, in elements.
    pub offset: u64,
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Strides, in elements.
    pub stride: Vec<usize>,
}

/// A decoded pickle object (tensors are references into storages, read later).
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `None`.
    None,
    /// `True` / `False`.
    Bool(bool),
    /// An integer that fits 64 bits.
    Int(i64),
    /// A wider integer, as its little-endian two's-complement bytes (the legacy magic number).
    BigInt(Vec<u8>),
    /// A float.
    Float(f64),
    /// A string.
    Str(String),
    /// A tuple.
    Tuple(Vec<Value>),
    /// A list.
    List(Vec<Value>),
    /// A dict (or `OrderedDict`), in insertion order.
    Dict(Vec<(Value, Value)>),
    /// An allow-listed global.
    Global(Global),
    /// A storage's persistent id.
    Storage(StorageRef),
    /// A tensor.
    Tensor(TensorRef),
    /// The stack marker of `MARK`.
    Mark,
}

impl Value {
    /// Objects in this value (itself and everything inside), counted up to `limit`.
    fn count(&self, limit: u64) -> u64 {
        let mut n = 1u64;
        let children: Box<dyn Iterator<Item = &Value>> = match self {
            Value::Tuple(v) | Value::List(v) => Box::new(v.iter()),
            Value::Dict(kv) => Box::new(kv.iter().flat_map(|(k, v)| [k, v])),
            _ => return 1,
        };
        for c in children {
            n = n.saturating_add(c.count(limit.saturating_sub(n)));
            if n > limit {
                return n;
            }
        }
        n
    }

    /// Nesting depth (1 for a scalar).
    fn depth(&self) -> u32 {
        match self {
            Value::Tuple(v) | Value::List(v) => 1 + v.iter().map(Value::depth).max().unwrap_or(0),
            Value::Dict(kv) => {
                1 + kv
                    .iter()
                    .map(|(k, v)| k.depth().max(v.depth()))
                    .max()
                    .unwrap_or(0)
            }
            _ => 1,
        }
    }

    /// The string, if this is one.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
}

/// A reader that counts its bytes and stops at [`MAX_PICKLE_BYTES`].
struct Counted<'a, R: Read> {
    inner: &'a mut R,
    offset: u64,
}

impl<R: Read> Counted<'_, R> {
    fn bytes(&mut self, n: usize) -> Result<Vec<u8>, PickleError> {
        if self.offset + n as u64 > MAX_PICKLE_BYTES {
            return Err(PickleError::Limit {
                offset: self.offset,
                msg: format!("the pickle is longer than {MAX_PICKLE_BYTES} bytes"),
            });
        }
        // Grows with the bytes really read: a claimed length is never allocated up front.
        let mut buf = Vec::new();
        let got = (&mut *self.inner)
            .take(n as u64)
            .read_to_end(&mut buf)
            .map_err(|_| PickleError::Truncated {
                offset: self.offset,
            })?;
        self.offset += got as u64;
        if got < n {
            return Err(PickleError::Truncated {
                offset: self.offset,
            });
        }
        Ok(buf)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.bytes(1)?[0])
    }

    fn u16(&mut self) -> Result<u16, PickleError> {
        let b = self.bytes(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self) -> Result<u32, PickleError> {
        let b = self.bytes(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn line(&mut self) -> Result<String, PickleError> {
        let mut out = Vec::new();
        loop {
            match self.u8()? {
                b'\n' => break,
                c => out.push(c),
            }
            if out.len() > 256 {
                return Err(self.malformed("a GLOBAL name longer than 256 bytes"));
            }
        }
        Ok(String::from_utf8_lossy(&out).into_owned())
    }

    fn malformed(&self, msg: impl Into<String>) -> PickleError {
        PickleError::Malformed {
            offset: self.offset,
            msg: msg.into(),
        }
    }
}

/// The unpickler's state: stack, memo and the object budget.
struct Machine {
    stack: Vec<Value>,
    memo: std::collections::HashMap<u32, Value>,
    objects: u64,
}

/// Reads one pickle from `r` up to and including its `STOP`, leaving `r` just after it.
pub fn unpickle<R: Read>(r: &mut R) -> Result<Value, PickleError> {
    let mut input = Counted {
        inner: r,
        offset: 0,
    };
    let mut m = Machine {
        stack: Vec::new(),
        memo: std::collections::HashMap::new(),
        objects: 0,
    };
    loop {
        let at = input.offset;
        let op = input.u8()?;
        if op == b'.' {
            let top = m.pop(at)?;
            if !m.stack.is_empty() {
                return Err(input.malformed("objects left on the stack at STOP"));
            }
            return Ok(top);
        }
        m.step(op, at, &mut input)?;
    }
}

impl Machine {
    fn push(&mut self, v: Value, at: u64) -> Result<(), PickleError> {
        let n = v.count(MAX_OBJECTS);
        self.objects = self.objects.saturating_add(n);
        if self.objects > MAX_OBJECTS {
            return Err(PickleError::Limit {
                offset: at,
                msg: format!("more than {MAX_OBJECTS} objects"),
            });
        }
        if v.depth() > MAX_DEPTH {
            return Err(PickleError::Limit {
                offset: at,
                msg: format!("containers nested deeper than {MAX_DEPTH}"),
            });
        }
        self.stack.push(v);
        Ok(())
    }

    fn pop(&mut self, at: u64) -> Result<Value, PickleError> {
        match self.stack.pop() {
            Some(Value::Mark) | None => Err(PickleError::Malformed {
                offset: at,
                msg: "an opcode needs an object but the stack is empty".into(),
            }),
            Some(v) => Ok(v),
        }
    }

    fn pop_mark(&mut self, at: u64) -> Result<Vec<Value>, PickleError> {
        let Some(i) = self.stack.iter().rposition(|v| *v == Value::Mark) else {
            return Err(PickleError::Malformed {
                offset: at,
                msg: "no MARK on the stack".into(),
            });
        };
        let items = self.stack.split_off(i + 1);
        self.stack.pop();
        Ok(items)
    }

    fn top_mut(&mut self, at: u64) -> Result<&mut Value, PickleError> {
        self.stack.last_mut().ok_or(PickleError::Malformed {
            offset: at,
            msg: "an opcode needs an object but the stack is empty".into(),
        })
    }

    /// Appends `items` to the list on top, or key/value pairs to the dict on top.
    fn extend_top(&mut self, items: Vec<Value>, dict: bool, at: u64) -> Result<(), PickleError> {
        let bad = |what: &str| PickleError::Malformed {
            offset: at,
            msg: format!("{what} on an object that is not one"),
        };
        if items.iter().map(Value::depth).max().unwrap_or(0) + 1 > MAX_DEPTH {
            return Err(PickleError::Limit {
                offset: at,
                msg: format!("containers nested deeper than {MAX_DEPTH}"),
            });
        }
        match (self.top_mut(at)?, dict) {
            (Value::List(v), false) => v.extend(items),
            (Value::Dict(kv), true) => {
                if !items.len().is_multiple_of(2) {
                    return Err(bad("an odd number of SETITEMS entries"));
                }
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    kv.push((k, v));
                }
            }
            (_, false) => return Err(bad("APPEND")),
            (_, true) => return Err(bad("SETITEM")),
        }
        Ok(())
    }

    fn memo_get(&mut self, key: u32, at: u64) -> Result<(), PickleError> {
        let v = self.memo.get(&key).cloned().ok_or(PickleError::Malformed {
            offset: at,
            msg: format!("memo entry {key} does not exist"),
        })?;
        self.push(v, at)
    }

    fn memo_put(&mut self, key: u32, at: u64) -> Result<(), PickleError> {
        let v = self.top_mut(at)?.clone();
        self.objects = self.objects.saturating_add(v.count(MAX_OBJECTS));
        self.memo.insert(key, v);
        Ok(())
    }

    /// Executes one opcode (all but `STOP`).
    fn step<R: Read>(
        &mut self,
        op: u8,
        at: u64,
        input: &mut Counted<R>,
    ) -> Result<(), PickleError> {
        match op {
            0x80 => {
                let proto = input.u8()?;
                if proto > 5 {
                    return Err(input.malformed(format!("pickle protocol {proto}")));
                }
            }
            0x95 => {
                input.bytes(8)?; // FRAME: a length hint only.
            }
            b'}' => self.push(Value::Dict(Vec::new()), at)?,
            b']' => self.push(Value::List(Vec::new()), at)?,
            b')' => self.push(Value::Tuple(Vec::new()), at)?,
            b'(' => self.push(Value::Mark, at)?,
            b'c' => {
                let module = input.line()?;
                let name = input.line()?;
                self.push_global(module, name, at)?
            }
            0x93 => {
                let name = self.pop(at)?;
                let module = self.pop(at)?;
                match (module, name) {
                    (Value::Str(module), Value::Str(name)) => self.push_global(module, name, at)?,
                    _ => return Err(input.malformed("STACK_GLOBAL of non-strings")),
                }
            }
            b'q' => {
                let k = input.u8()?;
                self.memo_put(k.into(), at)?
            }
            b'r' => {
                let k = input.u32()?;
                self.memo_put(k, at)?
            }
            0x94 => {
                let k = self.memo.len() as u32;
                self.memo_put(k, at)?
            }
            b'h' => {
                let k = input.u8()?;
                self.memo_get(k.into(), at)?
            }
            b'j' => {
                let k = input.u32()?;
                self.memo_get(k, at)?
            }
            b't' => {
                let items = self.pop_mark(at)?;
                self.push(Value::Tuple(items), at)?
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.pop(at)?);
                }
                items.reverse();
                self.push(Value::Tuple(items), at)?
            }
            b'a' => {
                let v = self.pop(at)?;
                self.extend_top(vec![v], false, at)?
            }
            b'e' => {
                let items = self.pop_mark(at)?;
                self.extend_top(items, false, at)?
            }
            b's' => {
                let v = self.pop(at)?;
                let k = self.pop(at)?;
                self.extend_top(vec![k, v], true, at)?
            }
            b'u' => {
                let items = self.pop_mark(at)?;
                self.extend_top(items, true, at)?
            }
            b'0' => {
                self.pop(at)?;
            }
            b'Q' => {
                let pid = self.pop(at)?;
                let storage = storage_of(pid).map_err(|msg| input.malformed(msg))?;
                self.push(Value::Storage(storage), at)?
            }
            b'R' => {
                let args = self.pop(at)?;
                let callable = self.pop(at)?;
                let v = reduce(callable, args).map_err(|msg| input.malformed(msg))?;
                self.push(v, at)?
            }
            b'b' => {
                let state = self.pop(at)?;
                // An OrderedDict's BUILD sets attributes (a state dict's `_metadata`): ignored.
                match (self.top_mut(at)?, state) {
                    (Value::Dict(_), Value::Dict(_) | Value::None) => {}
                    _ => return Err(input.malformed("BUILD of an object other than a dict")),
                }
            }
            _ => self.step_scalar(op, at, input)?,
        }
        Ok(())
    }

    /// Executes one opcode that pushes a scalar or a string.
    fn step_scalar<R: Read>(
        &mut self,
        op: u8,
        at: u64,
        input: &mut Counted<R>,
    ) -> Result<(), PickleError> {
        match op {
            b'N' => self.push(Value::None, at)?,
            0x88 => self.push(Value::Bool(true), at)?,
            0x89 => self.push(Value::Bool(false), at)?,
            b'K' => {
                let v = input.u8()?;
                self.push(Value::Int(v.into()), at)?
            }
            b'M' => {
                let v = input.u16()?;
                self.push(Value::Int(v.into()), at)?
            }
            b'J' => {
                let v = input.u32()? as i32;
                self.push(Value::Int(v.into()), at)?
            }
            0x8a => {
                let n = input.u8()? as usize;
                let b = input.bytes(n)?;
                self.push(long_value(b), at)?
            }
            b'G' => {
                let b = input.bytes(8)?;
                let v = f64::from_be_bytes(b.try_into().unwrap_or([0; 8]));
                self.push(Value::Float(v), at)?
            }
            b'X' | 0x8c | b'U' | b'T' | 0x8d => {
                let n = match op {
                    b'X' | b'T' => input.u32()? as u64,
                    0x8d => {
                        let b = input.bytes(8)?;
                        u64::from_le_bytes(b.try_into().unwrap_or([0; 8]))
                    }
                    _ => input.u8()? as u64,
                };
                let n = usize::try_from(n).map_err(|_| input.malformed("string too long"))?;
                let b = input.bytes(n)?;
                self.push(Value::Str(String::from_utf8_lossy(&b).into_owned()), at)?
            }
            _ => {
                return Err(PickleError::Opcode {
                    opcode: op,
                    offset: at,
                })
            }
        }
        Ok(())
    }

    fn push_global(&mut self, module: String, name: String, at: u64) -> Result<(), PickleError> {
        match Global::resolve(&module, &name) {
            Some(g) => self.push(Value::Global(g), at),
            None => Err(PickleError::Refused {
                module,
                name,
                offset: at,
            }),
        }
    }
}

/// A `LONG1` integer: `i64` when it fits, the raw bytes otherwise.
fn long_value(b: Vec<u8>) -> Value {
    if b.is_empty() {
        return Value::Int(0);
    }
    if b.len() > 8 {
        return Value::BigInt(b);
    }
    let neg = b[b.len() - 1] & 0x80 != 0;
    let mut full = [if neg { 0xff } else { 0 }; 8];
    full[..b.len()].copy_from_slice(&b);
    Value::Int(i64::from_le_bytes(full))
}

fn int_of(v: &Value, what: &str) -> Result<u64, String> {
    match v {
        Value::Int(i) if *i >= 0 => Ok(*i as u64),
        other => Err(format!("{what} is {other:?}, not a non-negative integer")),
    }
}

fn dims_of(v: &Value, what: &str) -> Result<Vec<usize>, String> {
    match v {
        Value::Tuple(items) | Value::List(items) => items
            .iter()
            .map(|i| {
                int_of(i, what)
                    .and_then(|n| usize::try_from(n).map_err(|_| format!("{what} {n} too large")))
            })
            .collect(),
        other => Err(format!("{what} is {other:?}, not a tuple")),
    }
}

/// A storage from its persistent id `('storage', StorageType, key, location, numel[, view])`.
fn storage_of(pid: Value) -> Result<StorageRef, String> {
    let Value::Tuple(items) = pid else {
        return Err("a persistent id that is not a tuple".into());
    };
    match items.as_slice() {
        [Value::Str(tag), Value::Global(Global::Storage(dtype)), Value::Str(key), Value::Str(_), numel, rest @ ..]
            if tag == "storage" && rest.iter().all(|v| *v == Value::None) && rest.len() <= 1 =>
        {
            Ok(StorageRef {
                key: key.clone(),
                dtype: *dtype,
                numel: int_of(numel, "storage size")?,
            })
        }
        _ => Err(format!(
            "a persistent id that is not ('storage', type, key, location, size): {items:?}"
        )),
    }
}

/// The result of `REDUCE`: an empty `OrderedDict`, a tensor, or a parameter's tensor.
fn reduce(callable: Value, args: Value) -> Result<Value, String> {
    let Value::Tuple(args) = args else {
        return Err("REDUCE arguments that are not a tuple".into());
    };
    match callable {
        Value::Global(Global::OrderedDict) if args.is_empty() => Ok(Value::Dict(Vec::new())),
        Value::Global(Global::RebuildTensorV2 | Global::RebuildTensor) if args.len() >= 4 => {
            let Value::Storage(storage) = &args[0] else {
                return Err("a tensor rebuilt from something other than a storage".into());
            };
            Ok(Value::Tensor(TensorRef {
                storage: storage.clone(),
                offset: int_of(&args[1], "tensor offset")?,
                shape: dims_of(&args[2], "tensor size")?,
                stride: dims_of(&args[3], "tensor stride")?,
            }))
        }
        Value::Global(Global::RebuildParameter) if !args.is_empty() => match &args[0] {
            t @ Value::Tensor(_) => Ok(t.clone()),
            _ => Err("a parameter rebuilt from something other than a tensor".into()),
        },
        other => Err(format!("REDUCE of {other:?} with {} arguments", args.len())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(bytes: &[u8]) -> Result<Value, PickleError> {
        unpickle(&mut &bytes[..])
    }

    #[test]
    fn reads_a_dict_of_plain_values() {
        // {'epoch': 7, 'name': 'x', 'l': [1, 2.5]} written by protocol 2.
        let mut p = vec![0x80, 2, b'}', b'q', 0, b'('];
        p.extend(b"X\x05\x00\x00\x00epochK\x07");
        p.extend(b"X\x04\x00\x00\x00nameX\x01\x00\x00\x00x");
        p.extend(b"X\x01\x00\x00\x00l]q\x01(K\x01G");
        p.extend(2.5f64.to_be_bytes());
        p.extend(b"eu.");
        let v = run(&p).unwrap();
        let Value::Dict(kv) = v else { panic!() };
        assert_eq!(kv[0], (Value::Str("epoch".into()), Value::Int(7)));
        assert_eq!(kv[2].1, Value::List(vec![Value::Int(1), Value::Float(2.5)]));
    }

    #[test]
    fn a_reduce_payload_naming_os_system_is_refused_at_its_global() {
        // What `pickle.dumps` writes for a class whose __reduce__ returns (os.system, ('id',)).
        let p = b"\x80\x02cposix\nsystem\nq\x00X\x02\x00\x00\x00idq\x01\x85q\x02Rq\x03.";
        let e = run(p).unwrap_err();
        assert_eq!(
            e,
            PickleError::Refused {
                module: "posix".into(),
                name: "system".into(),
                offset: 2
            }
        );
        assert!(e.to_string().contains("data, not code"), "{e}");
        let e = run(b"\x80\x02cos\nsystem\n.").unwrap_err().to_string();
        assert!(e.contains("`os.system`"), "{e}");
        let e = run(b"\x80\x04\x8c\x08builtins\x8c\x04evalq\x00\x93.").unwrap_err();
        assert!(matches!(e, PickleError::Refused { .. }), "{e}");
    }

    #[test]
    fn truncated_unknown_and_deep_pickles_are_errors() {
        let e = run(b"\x80\x02}q\x00(X\x05\x00\x00\x00ep").unwrap_err();
        assert!(matches!(e, PickleError::Truncated { .. }), "{e}");
        assert!(e.to_string().contains("truncated"));
        let e = run(b"\x80\x02}").unwrap_err();
        assert!(matches!(e, PickleError::Truncated { offset: 3 }), "{e}");
        let e = run(b"\x80\x02i__main__\nX\n.").unwrap_err();
        assert!(matches!(e, PickleError::Opcode { opcode: b'i', .. }), "{e}");
        // A string claiming 4 GiB is refused by the byte limit, not allocated.
        let e = run(b"\x80\x02X\xff\xff\xff\xff").unwrap_err();
        assert!(matches!(e, PickleError::Limit { .. }), "{e}");
        let mut deep = vec![0x80, 2, b')'];
        deep.extend(std::iter::repeat_n(0x85, 100));
        deep.push(b'.');
        let e = run(&deep).unwrap_err();
        assert!(matches!(e, PickleError::Limit { .. }), "{e}");
        let e = run(b"\x80\x02.").unwrap_err();
        assert!(matches!(e, PickleError::Malformed { .. }), "{e}");
    }

    #[test]
    fn memo_doubling_is_stopped_by_the_object_budget() {
        // l = [0]; then 40 times: l = [l, l] through the memo: 2^40 objects if copied freely.
        let mut p = vec![0x80, 2, b']', b'K', 0, b'a', b'q', 0];
        for _ in 0..40 {
            p.extend([b']', b'h', 0, b'a', b'h', 0, b'a', b'q', 0]);
        }
        p.push(b'.');
        let e = run(&p).unwrap_err();
        assert!(matches!(e, PickleError::Limit { .. }), "{e}");
    }

    #[test]
    fn a_tensor_and_its_storage_are_read_from_allow_listed_globals() {
        let mut p = b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n(".to_vec();
        p.extend(b"(X\x07\x00\x00\x00storagectorch\nFloatStorage\nX\x01\x00\x00\x000");
        p.extend(b"X\x03\x00\x00\x00cpuK\x06tQ");
        p.extend(b"K\x00K\x02K\x03\x86K\x03K\x01\x86\x89ccollections\nOrderedDict\n)RtR.");
        let Value::Tensor(t) = run(&p).unwrap() else {
            panic!()
        };
        assert_eq!((t.shape, t.stride, t.offset), (vec![2, 3], vec![3, 1], 0));
        assert_eq!(t.storage.key, "0");
        assert_eq!((t.storage.dtype, t.storage.numel), (StorageDtype::F32, 6));
    }
}
