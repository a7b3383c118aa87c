//! The restricted pickle machine behind `pth` (see its module comment for why): the opcodes a
//! state_dict uses, plain values, and no callable beyond `Callable`.

use anyhow::{anyhow, bail, Context, Result};
use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

use super::{Dtype, StorageRef, TensorRef};

/// Runs a pickle to its STOP and returns the value it leaves.
pub(super) fn run(bytes: &[u8]) -> Result<Value> {
    Machine::default().run(bytes)
}

/// The only callables a pickle may name; each builds data.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Callable {
    OrderedDict,
    RebuildTensorV2,
    RebuildParameter,
    RebuildParameterWithState,
    Storage(Dtype),
}

impl Callable {
    fn resolve(module: &str, name: &str) -> Option<Callable> {
        Some(match (module, name) {
            ("collections", "OrderedDict") => Callable::OrderedDict,
            ("torch._utils", "_rebuild_tensor_v2") => Callable::RebuildTensorV2,
            ("torch._utils", "_rebuild_parameter") => Callable::RebuildParameter,
            ("torch._utils", "_rebuild_parameter_with_state") => {
                Callable::RebuildParameterWithState
            }
            ("torch", storage) => Callable::Storage(Dtype::from_storage_name(storage)?),
            _ => return None,
        })
    }
}

/// What `Callable::resolve` accepts, for error messages.
const ACCEPTED: &str = "collections.OrderedDict, torch._utils._rebuild_tensor_v2, torch._utils._rebuild_parameter(_with_state) and torch.<Type>Storage";

#[derive(Clone, Debug)]
pub(super) enum Value {
    Mark,
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    /// Its length: nothing in a state_dict reads bytes.
    Bytes(usize),
    Tuple(Rc<Vec<Value>>),
    List(Rc<RefCell<Vec<Value>>>),
    Dict(Rc<RefCell<Vec<(Value, Value)>>>),
    Callable(Callable),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
}

impl Value {
    pub(super) fn describe(&self) -> String {
        match self {
            Value::Mark => "a mark".into(),
            Value::None => "None".into(),
            Value::Bool(b) => format!("the bool {b}"),
            Value::Int(i) => format!("the int {i}"),
            Value::Float(f) => format!("the float {f}"),
            Value::Str(s) => format!("the string {s:?}"),
            Value::Bytes(n) => format!("{n} bytes"),
            Value::Tuple(_) => "a tuple".into(),
            Value::List(_) => "a list".into(),
            Value::Dict(_) => "a dict".into(),
            Value::Callable(c) => format!("the function {c:?}"),
            Value::Storage(_) => "a storage".into(),
            Value::Tensor(_) => "a tensor".into(),
        }
    }

    fn int(&self) -> Result<i64> {
        match self {
            Value::Int(i) => Ok(*i),
            other => bail!("expected an int, found {}", other.describe()),
        }
    }

    fn ints(&self) -> Result<Vec<i64>> {
        match self {
            Value::Tuple(items) => items.iter().map(Value::int).collect(),
            Value::List(items) => items.borrow().iter().map(Value::int).collect(),
            other => bail!("expected a tuple of ints, found {}", other.describe()),
        }
    }
}

/// A pickle machine that only builds values (see the module comment).
#[derive(Default)]
struct Machine {
    stack: Vec<Value>,
    memo: HashMap<u32, Value>,
}

struct Input<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Input<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or_else(|| anyhow!("the pickle ends early (byte {})", self.pos))?;
        let s = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }

    fn u64_len(&mut self) -> Result<usize> {
        let n = u64::from_le_bytes(self.take(8)?.try_into().unwrap());
        usize::try_from(n).map_err(|_| anyhow!("length {n} too large"))
    }

    fn line(&mut self) -> Result<&'a str> {
        let rest = &self.bytes[self.pos..];
        let end = memchr::memchr(b'\n', rest)
            .ok_or_else(|| anyhow!("unterminated GLOBAL at byte {}", self.pos))?;
        let s = std::str::from_utf8(&rest[..end]).context("GLOBAL name is not UTF-8")?;
        self.pos += end + 1;
        Ok(s)
    }

    fn string(&mut self, n: usize) -> Result<String> {
        Ok(std::str::from_utf8(self.take(n)?)
            .context("a string is not UTF-8")?
            .to_owned())
    }
}

impl Machine {
    fn pop(&mut self) -> Result<Value> {
        self.stack
            .pop()
            .ok_or_else(|| anyhow!("pickle stack underflow"))
    }

    fn top(&mut self) -> Result<&mut Value> {
        self.stack
            .last_mut()
            .ok_or_else(|| anyhow!("pickle stack underflow"))
    }

    /// Pops everything above the topmost mark, and the mark.
    fn pop_mark(&mut self) -> Result<Vec<Value>> {
        let at = self
            .stack
            .iter()
            .rposition(|v| matches!(v, Value::Mark))
            .ok_or_else(|| anyhow!("no MARK on the pickle stack"))?;
        let items = self.stack.split_off(at + 1);
        self.stack.pop();
        Ok(items)
    }

    fn memo_get(&self, key: u32) -> Result<Value> {
        self.memo
            .get(&key)
            .cloned()
            .ok_or_else(|| anyhow!("memo entry {key} is not set"))
    }

    fn memo_put(&mut self, key: u32) -> Result<()> {
        let v = self
            .stack
            .last()
            .cloned()
            .ok_or_else(|| anyhow!("memo of an empty stack"))?;
        self.memo.insert(key, v);
        Ok(())
    }

    fn set_items(&mut self, items: Vec<Value>) -> Result<()> {
        if !items.len().is_multiple_of(2) {
            bail!("SETITEMS with an odd number of items");
        }
        let Value::Dict(d) = self.top()? else {
            bail!("SETITEM on something that is not a dict");
        };
        let mut d = d.borrow_mut();
        let mut it = items.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            d.push((k, v));
        }
        Ok(())
    }

    fn append(&mut self, items: Vec<Value>) -> Result<()> {
        let Value::List(l) = self.top()? else {
            bail!("APPEND on something that is not a list");
        };
        l.borrow_mut().extend(items);
        Ok(())
    }

    fn run(mut self, bytes: &[u8]) -> Result<Value> {
        let mut input = Input { bytes, pos: 0 };
        loop {
            let at = input.pos;
            let op = input.u8()?;
            match op {
                0x80 => {
                    input.u8()?; // PROTO
                }
                0x95 => {
                    input.take(8)?; // FRAME
                }
                b'.' => return self.pop(), // STOP
                b'(' => self.stack.push(Value::Mark),
                b'}' => self.stack.push(Value::Dict(Default::default())),
                b']' => self.stack.push(Value::List(Default::default())),
                b')' => self.stack.push(Value::Tuple(Default::default())),
                b'd' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::Dict(Default::default()));
                    self.set_items(items)?;
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::List(Rc::new(RefCell::new(items))));
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::Tuple(Rc::new(items)));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        bail!("pickle stack underflow at byte {at}");
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.stack.push(Value::Tuple(Rc::new(items)));
                }
                b'N' => self.stack.push(Value::None),
                0x88 => self.stack.push(Value::Bool(true)),
                0x89 => self.stack.push(Value::Bool(false)),
                b'J' => {
                    let v = i32::from_le_bytes(input.take(4)?.try_into().unwrap());
                    self.stack.push(Value::Int(v as i64));
                }
                b'K' => {
                    let v = input.u8()?;
                    self.stack.push(Value::Int(v as i64));
                }
                b'M' => {
                    let v = u16::from_le_bytes(input.take(2)?.try_into().unwrap());
                    self.stack.push(Value::Int(v as i64));
                }
                0x8a => {
                    // LONG1: little-endian two's complement of up to 8 bytes.
                    let n = input.u8()? as usize;
                    let b = input.take(n)?;
                    if n > 8 {
                        bail!("an integer of {n} bytes at byte {at}");
                    }
                    let mut buf = if b.last().is_some_and(|&x| x & 0x80 != 0) {
                        [0xffu8; 8]
                    } else {
                        [0u8; 8]
                    };
                    buf[..n].copy_from_slice(b);
                    self.stack.push(Value::Int(i64::from_le_bytes(buf)));
                }
                b'G' => {
                    let v = f64::from_be_bytes(input.take(8)?.try_into().unwrap());
                    self.stack.push(Value::Float(v));
                }
                b'X' => {
                    let n = input.u32()? as usize;
                    let s = input.string(n)?;
                    self.stack.push(Value::Str(s));
                }
                0x8c => {
                    let n = input.u8()? as usize;
                    let s = input.string(n)?;
                    self.stack.push(Value::Str(s));
                }
                0x8d => {
                    let n = input.u64_len()?;
                    let s = input.string(n)?;
                    self.stack.push(Value::Str(s));
                }
                b'U' | b'C' => {
                    let n = input.u8()? as usize;
                    input.take(n)?;
                    self.stack.push(Value::Bytes(n));
                }
                b'T' | b'B' => {
                    let n = input.u32()? as usize;
                    input.take(n)?;
                    self.stack.push(Value::Bytes(n));
                }
                b'c' => {
                    let module = input.line()?;
                    let name = input.line()?;
                    let outermost = self.stack.is_empty();
                    let callable = global(module, name, at, outermost)?;
                    self.stack.push(Value::Callable(callable));
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Value::Str(module), Value::Str(name)) = (&module, &name) else {
                        bail!("STACK_GLOBAL without two names at byte {at}");
                    };
                    let outermost = self.stack.is_empty();
                    let callable = global(module, name, at, outermost)?;
                    self.stack.push(Value::Callable(callable));
                }
                b'q' => {
                    let k = input.u8()? as u32;
                    self.memo_put(k)?;
                }
                b'r' => {
                    let k = input.u32()?;
                    self.memo_put(k)?;
                }
                0x94 => {
                    let k = self.memo.len() as u32;
                    self.memo_put(k)?;
                }
                b'h' => {
                    let k = input.u8()? as u32;
                    let v = self.memo_get(k)?;
                    self.stack.push(v);
                }
                b'j' => {
                    let k = input.u32()?;
                    let v = self.memo_get(k)?;
                    self.stack.push(v);
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.set_items(items)?;
                }
                b'a' => {
                    let v = self.pop()?;
                    self.append(vec![v])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    self.append(items)?;
                }
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let v = self.top()?.clone();
                    self.stack.push(v);
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let storage = persistent_storage(&pid).with_context(|| format!("byte {at}"))?;
                    self.stack.push(Value::Storage(Rc::new(storage)));
                }
                b'R' | 0x81 => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    let Value::Callable(func) = func else {
                        bail!("REDUCE of {} at byte {at}", func.describe());
                    };
                    let Value::Tuple(args) = args else {
                        bail!("REDUCE with {} for arguments at byte {at}", args.describe());
                    };
                    let v = call(func, &args).with_context(|| format!("{func:?} at byte {at}"))?;
                    self.stack.push(v);
                }
                b'b' => {
                    // BUILD: an OrderedDict's state is its `_metadata` (BatchNorm versions);
                    // nothing wrizz needs, and no attribute of anything else is set.
                    let _state = self.pop()?;
                    if !matches!(self.top()?, Value::Dict(_)) {
                        bail!("BUILD on {} at byte {at}", self.top()?.describe());
                    }
                }
                other => {
                    bail!("pickle opcode 0x{other:02x} at byte {at} is not one a state_dict uses")
                }
            }
        }
    }
}

/// `outermost`: nothing is on the stack yet, so the file's top object is built by it: with an
/// unknown global, that is `torch.save(model)`'s whole pickled module.
fn global(module: &str, name: &str, at: usize, outermost: bool) -> Result<Callable> {
    Callable::resolve(module, name).ok_or_else(|| {
        let what = match outermost {
            true => "the file's top object is made by it, so it is not a state_dict (that is how torch.save(model) stores a whole model)",
            false => "only state_dicts are read",
        };
        anyhow!(
            "refusing `{module}.{name}` (GLOBAL at byte {at}): {what}. A .pth pickle can run any code it names, so wrizz calls nothing but {ACCEPTED}. If the file is trusted, re-save its weights with PyTorch (where `{module}` can be imported): torch.save(torch.load('IN.pth', map_location='cpu', weights_only=False).state_dict(), 'OUT.pth') for a whole model, or save them as .safetensors"
        )
    })
}

/// `('storage', torch.<Type>Storage, key, location, numel)`, the persistent id `torch.save`
/// writes for each storage.
fn persistent_storage(pid: &Value) -> Result<StorageRef> {
    let Value::Tuple(t) = pid else {
        bail!("persistent id is {}, not a tuple", pid.describe());
    };
    match t.as_slice() {
        [Value::Str(tag), Value::Callable(Callable::Storage(dtype)), Value::Str(key), _location, numel]
            if tag == "storage" =>
        {
            let numel = usize::try_from(numel.int()?).context("negative storage size")?;
            if key.contains('/') || key.contains("..") {
                bail!("storage key {key:?} is not a plain name");
            }
            Ok(StorageRef {
                dtype: *dtype,
                key: key.clone(),
                numel,
            })
        }
        _ => bail!("persistent id is not ('storage', torch.<Type>Storage, key, location, numel)"),
    }
}

fn call(func: Callable, args: &[Value]) -> Result<Value> {
    match func {
        Callable::OrderedDict => {
            if !args.is_empty() {
                bail!("OrderedDict with arguments");
            }
            Ok(Value::Dict(Default::default()))
        }
        Callable::RebuildTensorV2 => {
            // (storage, storage_offset, size, stride, requires_grad, backward_hooks[, metadata])
            let [Value::Storage(storage), offset, size, stride, ..] = args else {
                bail!("expected (storage, offset, size, stride, ...)");
            };
            if !(6..=7).contains(&args.len()) {
                bail!("{} arguments, expected 6 or 7", args.len());
            }
            Ok(Value::Tensor(Rc::new(TensorRef {
                storage: storage.clone(),
                offset: offset.int()?,
                size: size.ints()?,
                stride: stride.ints()?,
            })))
        }
        Callable::RebuildParameter | Callable::RebuildParameterWithState => match args.first() {
            Some(Value::Tensor(t)) => Ok(Value::Tensor(t.clone())),
            _ => bail!("expected a tensor as first argument"),
        },
        Callable::Storage(_) => bail!("a storage type is not called in a state_dict"),
    }
}
