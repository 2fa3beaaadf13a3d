//! The pickle machine: `data.pkl` interpreted by a data-only virtual machine that never imports,
//! calls or executes anything. A pickle is a program for a small stack machine whose `GLOBAL` and
//! `REDUCE` instructions import and call any Python function (so `torch.load(weights_only=False)`
//! of an untrusted file runs its author's code); here `GLOBAL`/`STACK_GLOBAL` resolve only through
//! the allow-list in `globals.rs`, `REDUCE` applies those as data constructors, the opcodes
//! `torch.save` never writes (INST, OBJ, EXT*, protocol 0's text forms, out-of-band buffers) are
//! refused, and BUILD is accepted only on a dict (its state, a state dict's `_metadata`, is
//! ignored). The stack, memo, object count and nesting are bounded, and so are the work and the
//! bytes: the opcodes executed ([`MAX_PICKLE_OPS`]) and every byte of strings and names the reader
//! materializes, each copy counted ([`MAX_PICKLE_MATERIALIZED_BYTES`]: a 12 KB pickle that shares one
//! long key through the memo and reaches it a million times would otherwise spell out gigabytes of
//! names). So a hostile or truncated pickle yields an error, never a panic, an allocation out of
//! proportion to the file or a run of minutes. The result is flattened into dotted names for the
//! archive API.

use super::dtype::PtDtype;
use super::globals::Global;
use super::opcodes::{op, opcode_name};
use super::problem::{Cx, CORRUPT, RESAVE};
use crate::error::{LoadError, Result};
use crate::limits::{MAX_PICKLE_MATERIALIZED_BYTES, MAX_PICKLE_OPS};
use std::collections::HashMap;

/// Real state-dict pickles take ~100 bytes a tensor; this is far above any model's.
const MAX_PICKLE_BYTES: usize = 256 << 20;
const MAX_OBJECTS: usize = 16 << 20;
const MAX_STACK: usize = 1 << 20;
const MAX_MEMO: usize = 16 << 20;
/// Containers inside containers (marks open at once, and dict levels when flattening).
const MAX_NESTING: usize = 256;
const MAX_RANK: usize = 64;
/// Objects visited when flattening: bounds a small pickle that shares one list many times over
/// (each visit of a tensor costs a copy of its description; real checkpoints have at most ~1e5).
const VISIT_BUDGET: usize = 1 << 20;

/// An index into the VM's object arena. Python objects are shared by reference (the memo hands
/// out the same list twice, and APPENDS mutates it afterwards), so values live in one arena and
/// containers hold indices; cyclic references are harmless there.
type Id = usize;

/// Interprets the pickle (`data.pkl`) and flattens what it builds: the tensors and the plain
/// values, by dotted name, in order.
pub(super) fn load(cx: &Cx, pickle: &[u8]) -> Result<Flat> {
    if pickle.len() > MAX_PICKLE_BYTES {
        return Err(cx.err(
            format!(
                "has a {} MiB pickle, more than the {} MiB this reader accepts",
                pickle.len() >> 20,
                MAX_PICKLE_BYTES >> 20
            ),
            "convert it to safetensors",
        ));
    }
    let vm = Vm::run(cx, pickle)?;
    let bytes = MAX_PICKLE_MATERIALIZED_BYTES.saturating_sub(vm.materialized);
    let mut flat = Flat { tensors: Vec::new(), other: Vec::new(), budget: VISIT_BUDGET, bytes };
    vm.flatten(vm.root, String::new(), 0, &mut flat)?;
    Ok(flat)
}

#[derive(Debug)]
enum Obj {
    None,
    Bool(bool),
    Int(i64),
    /// An integer beyond i64, of this many bytes.
    BigInt(usize),
    Float(f64),
    Str(String),
    /// Only the length matters to a reader that never uses the contents.
    Bytes(usize),
    Tuple(Vec<Id>),
    List(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    Global(Global),
    Storage(Box<Storage>),
    Tensor(Box<TensorSpec>),
}

#[derive(Debug)]
struct Storage {
    key: String,
    dtype: PtDtype,
}

#[derive(Debug, Clone)]
/// A tensor as the pickle describes it: its storage (the record key and dtype) and its view of it.
pub(super) struct TensorSpec {
    pub(super) key: String,
    pub(super) dtype: PtDtype,
    pub(super) offset: usize,
    pub(super) shape: Vec<usize>,
    pub(super) strides: Vec<usize>,
}

/// What flattening found: tensors and plain values by dotted name, in order.
pub(super) struct Flat {
    pub(super) tensors: Vec<(String, TensorSpec)>,
    pub(super) other: Vec<(String, String)>,
    /// Objects still to visit.
    budget: usize,
    /// Bytes of names and descriptions still to be made.
    bytes: usize,
}

impl Flat {
    /// Charge `n` bytes about to be materialized against the budget.
    fn spend(&mut self, cx: &Cx, n: usize) -> Result<()> {
        self.bytes = self.bytes.checked_sub(n).ok_or_else(|| too_many_bytes(cx))?;
        Ok(())
    }
}

fn too_many_bytes(cx: &Cx) -> LoadError {
    cx.err(
        format!(
            "would make the reader spell out more than {} MiB of names and strings (counting each copy of \
             a shared one)",
            MAX_PICKLE_MATERIALIZED_BYTES >> 20
        ),
        RESAVE,
    )
}

struct Vm<'c, 'p> {
    cx: &'c Cx<'p>,
    objs: Vec<Obj>,
    stack: Vec<Id>,
    /// Stack lengths at each open MARK.
    marks: Vec<usize>,
    memo: HashMap<u32, Id>,
    root: Id,
    /// Bytes of strings copied out of the arena so far (storage and tensor keys).
    materialized: usize,
}

impl<'c, 'p> Vm<'c, 'p> {
    /// Interprets the pickle up to STOP.
    fn run(cx: &'c Cx<'p>, data: &[u8]) -> Result<Vm<'c, 'p>> {
        let mut vm = Vm {
            cx,
            objs: Vec::new(),
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
            root: 0,
            materialized: 0,
        };
        let mut inp = Input { data, pos: 0 };
        for ops in 0.. {
            let at = inp.pos;
            if ops >= MAX_PICKLE_OPS {
                return Err(cx.err(format!("its pickle runs more than {MAX_PICKLE_OPS} opcodes"), RESAVE));
            }
            let Some(&code) = data.get(at) else {
                return Err(vm.bad(at, "ends before its STOP opcode"));
            };
            inp.pos += 1;
            vm.step(&mut inp, code).map_err(|e| match e {
                Step::Err(e) => e,
                Step::Msg(m) => vm.bad(at, &format!("{} ({}): {m}", opcode_name(code), op_hex(code))),
            })?;
            if code == op::STOP {
                return Ok(vm);
            }
        }
        unreachable!("the opcode count is bounded above")
    }

    /// Charge `n` bytes about to be copied out of the arena.
    fn spend(&mut self, n: usize) -> Result<(), Step> {
        self.materialized = self.materialized.saturating_add(n);
        if self.materialized > MAX_PICKLE_MATERIALIZED_BYTES {
            return Err(Step::Err(too_many_bytes(self.cx)));
        }
        Ok(())
    }

    fn bad(&self, at: usize, what: &str) -> LoadError {
        self.cx.err(format!("its pickle (`data.pkl`) is malformed at byte {at}: {what}"), CORRUPT)
    }

    fn step(&mut self, inp: &mut Input, code: u8) -> Result<(), Step> {
        match code {
            op::PROTO => {
                let v = inp.u8()?;
                if v > 5 {
                    return Err(msg(format!("pickle protocol {v} is newer than the 5 this reader knows")));
                }
            }
            op::FRAME => {
                // Frames only group opcodes for buffered reading; the opcodes inside are read as usual.
                inp.u64()?;
            }
            op::STOP => {
                self.root = self.pop()?;
            }
            op::MARK => {
                if self.marks.len() >= MAX_NESTING {
                    return Err(msg(format!("more than {MAX_NESTING} nested containers")));
                }
                self.marks.push(self.stack.len());
            }
            op::POP => {
                // As CPython: a MARK on top is popped like a value.
                if self.marks.last() == Some(&self.stack.len()) {
                    self.marks.pop();
                } else {
                    self.pop()?;
                }
            }
            op::POP_MARK => {
                self.pop_mark()?;
            }
            op::DUP => {
                let top = self.top()?;
                self.push_id(top)?;
            }
            op::EMPTY_DICT => self.push(Obj::Dict(Vec::new()))?,
            op::EMPTY_LIST => self.push(Obj::List(Vec::new()))?,
            op::EMPTY_TUPLE => self.push(Obj::Tuple(Vec::new()))?,
            op::TUPLE => {
                let items = self.pop_mark()?;
                self.push(Obj::Tuple(items))?;
            }
            op::TUPLE1..=op::TUPLE3 => {
                let n = usize::from(code - op::TUPLE1 + 1);
                let items = self.pop_n(n)?;
                self.push(Obj::Tuple(items))?;
            }
            op::LIST => {
                let items = self.pop_mark()?;
                self.push(Obj::List(items))?;
            }
            op::DICT => {
                let items = self.pop_mark()?;
                let pairs = pairs(items)?;
                self.push(Obj::Dict(pairs))?;
            }
            op::APPEND => {
                let v = self.pop()?;
                let list = self.top()?;
                self.list_mut(list)?.push(v);
            }
            op::APPENDS => {
                let items = self.pop_mark()?;
                let list = self.top()?;
                self.list_mut(list)?.extend(items);
            }
            op::SETITEM => {
                let v = self.pop()?;
                let k = self.pop()?;
                let dict = self.top()?;
                self.dict_mut(dict)?.push((k, v));
            }
            op::SETITEMS => {
                let items = self.pop_mark()?;
                let pairs = pairs(items)?;
                let dict = self.top()?;
                self.dict_mut(dict)?.extend(pairs);
            }
            op::BINPUT => {
                let i = inp.u8()?.into();
                self.put(i)?;
            }
            op::LONG_BINPUT => {
                let i = inp.u32()?;
                self.put(i)?;
            }
            op::MEMOIZE => {
                let i = u32::try_from(self.memo.len()).map_err(|_| msg("memo too large"))?;
                self.put(i)?;
            }
            op::BINGET => {
                let i = inp.u8()?.into();
                self.get(i)?;
            }
            op::LONG_BINGET => {
                let i = inp.u32()?;
                self.get(i)?;
            }
            op::BININT => {
                let v = inp.u32()? as i32;
                self.push(Obj::Int(v.into()))?;
            }
            op::BININT1 => {
                let v = inp.u8()?;
                self.push(Obj::Int(v.into()))?;
            }
            op::BININT2 => {
                let v = inp.u16()?;
                self.push(Obj::Int(v.into()))?;
            }
            op::LONG1 => {
                let n = usize::from(inp.u8()?);
                let b = inp.take(n)?;
                let obj = if n <= 8 {
                    // Two's complement, little-endian, sign-extended from its top byte.
                    let fill = if b.last().is_some_and(|&x| x & 0x80 != 0) { 0xFF } else { 0 };
                    let mut buf = [fill; 8];
                    buf[..n].copy_from_slice(b);
                    Obj::Int(i64::from_le_bytes(buf))
                } else {
                    Obj::BigInt(n)
                };
                self.push(obj)?;
            }
            op::BINFLOAT => {
                let v = f64::from_bits(inp.u64()?.swap_bytes());
                self.push(Obj::Float(v))?;
            }
            op::NONE => self.push(Obj::None)?,
            op::NEWTRUE => self.push(Obj::Bool(true))?,
            op::NEWFALSE => self.push(Obj::Bool(false))?,
            op::BINUNICODE | op::SHORT_BINUNICODE | op::BINUNICODE8 => {
                let n = match code {
                    op::BINUNICODE => inp.u32()?.into(),
                    op::SHORT_BINUNICODE => inp.u8()?.into(),
                    _ => inp.u64()?,
                };
                // `take` checks the length against the bytes that are there before anything is allocated.
                let b = inp.take(usize::try_from(n).unwrap_or(usize::MAX))?;
                let s = std::str::from_utf8(b).map_err(|_| msg("a string that is not UTF-8"))?;
                self.push(Obj::Str(s.to_string()))?;
            }
            op::BINSTRING | op::SHORT_BINSTRING => {
                // Python 2 `str`: bytes, read as Latin-1 like `torch.load(encoding="latin1")`.
                let n = if code == op::BINSTRING {
                    let n = inp.u32()? as i32;
                    usize::try_from(n).map_err(|_| msg("a negative string length"))?
                } else {
                    usize::from(inp.u8()?)
                };
                let s = inp.take(n)?.iter().map(|&c| char::from(c)).collect();
                self.push(Obj::Str(s))?;
            }
            op::BINBYTES | op::SHORT_BINBYTES | op::BINBYTES8 => {
                let n = match code {
                    op::BINBYTES => inp.u32()?.into(),
                    op::SHORT_BINBYTES => inp.u8()?.into(),
                    _ => inp.u64()?,
                };
                let b = inp.take(usize::try_from(n).unwrap_or(usize::MAX))?;
                self.push(Obj::Bytes(b.len()))?;
            }
            op::GLOBAL => {
                let module = inp.line()?;
                let name = inp.line()?;
                let g = Global::resolve(self.cx, &module, &name).map_err(Step::Err)?;
                self.push(Obj::Global(g))?;
            }
            op::STACK_GLOBAL => {
                let name = self.pop()?;
                let module = self.pop()?;
                let (Obj::Str(module), Obj::Str(name)) = (&self.objs[module], &self.objs[name]) else {
                    return Err(msg("module and name are not strings"));
                };
                let g = Global::resolve(self.cx, module, name).map_err(Step::Err)?;
                self.push(Obj::Global(g))?;
            }
            op::REDUCE => {
                let args = self.pop()?;
                let f = self.pop()?;
                let out = self.reduce(f, args)?;
                self.push_id(out)?;
            }
            op::NEWOBJ | op::NEWOBJ_EX => {
                // `cls.__new__(cls, *args)`: only an empty OrderedDict can be made this way.
                if code == op::NEWOBJ_EX {
                    self.pop()?;
                }
                let _args = self.pop()?;
                let cls = self.pop()?;
                match self.objs[cls] {
                    Obj::Global(Global::OrderedDict) => self.push(Obj::Dict(Vec::new()))?,
                    _ => return Err(msg(format!("cannot create an instance of {}", self.what(cls)))),
                }
            }
            op::BUILD => {
                // An OrderedDict with attributes (a state dict's `_metadata`): the state is not needed.
                let _state = self.pop()?;
                let obj = self.top()?;
                if !matches!(self.objs[obj], Obj::Dict(_)) {
                    return Err(msg(format!("cannot set the state of {}", self.what(obj))));
                }
            }
            op::BINPERSID => {
                let pid = self.pop()?;
                let storage = self.persistent_load(pid)?;
                self.spend(storage.key.len())?;
                self.push(Obj::Storage(Box::new(storage)))?;
            }
            _ => {
                let what = format!(
                    "its pickle uses opcode {} ({}), which this reader does not support (it reads what \
                     `torch.save` writes with pickle protocols 2 to 5)",
                    opcode_name(code),
                    op_hex(code)
                );
                return Err(Step::Err(self.cx.err(what, RESAVE)));
            }
        }
        Ok(())
    }

    fn reduce(&mut self, f: Id, args: Id) -> Result<Id, Step> {
        let Obj::Global(g) = self.objs[f] else {
            return Err(msg(format!("cannot call {}", self.what(f))));
        };
        let Obj::Tuple(a) = &self.objs[args] else {
            return Err(msg("call arguments are not a tuple"));
        };
        let a = a.clone();
        let arity =
            |ok: bool| if ok { Ok(()) } else { Err(msg(format!("{} with {} arguments", g.describe(), a.len()))) };
        match g {
            Global::RebuildTensorV2 | Global::RebuildTensor => {
                // (storage, storage_offset, size, stride[, requires_grad, backward_hooks[, metadata]]); the
                // flags and hooks only matter to autograd.
                arity(if g == Global::RebuildTensor { a.len() == 4 } else { a.len() == 6 || a.len() == 7 })?;
                let Obj::Storage(s) = &self.objs[a[0]] else {
                    return Err(msg(format!("a tensor's storage is {}", self.what(a[0]))));
                };
                let (key, dtype) = (s.key.clone(), s.dtype);
                self.spend(key.len())?;
                let offset = self.index(a[1])?;
                let shape = self.indices(a[2])?;
                let mut strides = self.indices(a[3])?;
                if shape.len() != strides.len() {
                    return Err(msg(format!("a tensor with {} sizes but {} strides", shape.len(), strides.len())));
                }
                // A size-1 dim never moves the index, so its stride (any value torch liked) is not
                // bounded by the extent check; zero keeps the gather's index arithmetic in range.
                for (st, _) in strides.iter_mut().zip(&shape).filter(|(_, &n)| n == 1) {
                    *st = 0;
                }
                self.push_obj(Obj::Tensor(Box::new(TensorSpec { key, dtype, offset, shape, strides })))
            }
            Global::RebuildParameter | Global::RebuildParameterWithState => {
                // (data, requires_grad, backward_hooks[, state]): a Parameter is its data for reading.
                arity(a.len() == if g == Global::RebuildParameter { 3 } else { 4 })?;
                if !matches!(self.objs[a[0]], Obj::Tensor(_)) {
                    return Err(msg(format!("a parameter wraps {}", self.what(a[0]))));
                }
                Ok(a[0])
            }
            Global::OrderedDict => {
                arity(a.is_empty())?;
                self.push_obj(Obj::Dict(Vec::new()))
            }
            Global::CodecsEncode => {
                arity(a.len() == 2)?;
                let (Obj::Str(s), Obj::Str(enc)) = (&self.objs[a[0]], &self.objs[a[1]]) else {
                    return Err(msg("_codecs.encode of non-strings"));
                };
                if enc != "latin1" && enc != "latin-1" {
                    return Err(msg(format!("_codecs.encode with encoding `{enc}`")));
                }
                let n = s.len();
                self.spend(n)?;
                let Obj::Str(s) = &self.objs[a[0]] else { unreachable!("matched above") };
                if s.chars().any(|c| u32::from(c) > 0xFF) {
                    return Err(msg("_codecs.encode of a string outside Latin-1"));
                }
                let n = s.chars().count();
                self.push_obj(Obj::Bytes(n))
            }
            Global::StorageType(_) | Global::Dtype(_) => Err(msg(format!("cannot call {}", g.describe()))),
        }
    }

    /// BINPERSID's `('storage', storage_type, key, location, numel)`.
    fn persistent_load(&self, pid: Id) -> Result<Storage, Step> {
        let bad = || msg("a persistent id that is not ('storage', type, key, location, numel)");
        let Obj::Tuple(t) = &self.objs[pid] else { return Err(bad()) };
        let [tag, ty, key, _location, numel] = t.as_slice() else { return Err(bad()) };
        let (Obj::Str(tag), Obj::Global(ty), Obj::Str(key), Obj::Int(_)) =
            (&self.objs[*tag], &self.objs[*ty], &self.objs[*key], &self.objs[*numel])
        else {
            return Err(bad());
        };
        if tag != "storage" {
            return Err(bad());
        }
        let dtype = match ty {
            Global::StorageType(d) | Global::Dtype(d) => *d,
            _ => return Err(bad()),
        };
        Ok(Storage { key: key.clone(), dtype })
    }

    fn index(&self, id: Id) -> Result<usize, Step> {
        match self.objs[id] {
            Obj::Int(v) => usize::try_from(v).map_err(|_| msg(format!("a negative size, stride or offset ({v})"))),
            _ => Err(msg(format!("a size, stride or offset that is {}", self.what(id)))),
        }
    }

    fn indices(&self, id: Id) -> Result<Vec<usize>, Step> {
        let (Obj::Tuple(v) | Obj::List(v)) = &self.objs[id] else {
            return Err(msg(format!("a tensor size or stride that is {}", self.what(id))));
        };
        if v.len() > MAX_RANK {
            return Err(msg(format!("a tensor with {} dimensions (at most {MAX_RANK} are read)", v.len())));
        }
        v.iter().map(|&i| self.index(i)).collect()
    }

    /// A short description of an object, for messages.
    fn what(&self, id: Id) -> String {
        match &self.objs[id] {
            Obj::Global(g) => g.describe(),
            Obj::Tuple(_) => "a tuple".into(),
            Obj::List(_) => "a list".into(),
            Obj::Dict(_) => "a dict".into(),
            Obj::Storage(_) => "a storage".into(),
            Obj::Tensor(_) => "a tensor".into(),
            _ => describe(&self.objs[id]),
        }
    }

    fn push_obj(&mut self, o: Obj) -> Result<Id, Step> {
        if self.objs.len() >= MAX_OBJECTS {
            return Err(msg(format!("more than {MAX_OBJECTS} objects")));
        }
        self.objs.push(o);
        Ok(self.objs.len() - 1)
    }

    fn push(&mut self, o: Obj) -> Result<(), Step> {
        let id = self.push_obj(o)?;
        self.push_id(id)
    }

    fn push_id(&mut self, id: Id) -> Result<(), Step> {
        if self.stack.len() >= MAX_STACK {
            return Err(msg(format!("more than {MAX_STACK} values on the stack")));
        }
        self.stack.push(id);
        Ok(())
    }

    /// Values below the innermost MARK are out of reach until POP_MARK and friends, as in CPython.
    fn fence(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    fn pop(&mut self) -> Result<Id, Step> {
        if self.stack.len() <= self.fence() {
            return Err(underflow());
        }
        self.stack.pop().ok_or_else(underflow)
    }

    fn pop_n(&mut self, n: usize) -> Result<Vec<Id>, Step> {
        if self.stack.len() < self.fence() + n {
            return Err(underflow());
        }
        Ok(self.stack.split_off(self.stack.len() - n))
    }

    fn top(&self) -> Result<Id, Step> {
        if self.stack.len() <= self.fence() {
            return Err(underflow());
        }
        self.stack.last().copied().ok_or_else(underflow)
    }

    fn pop_mark(&mut self) -> Result<Vec<Id>, Step> {
        let m = self.marks.pop().ok_or_else(|| msg("no MARK to close"))?;
        Ok(self.stack.split_off(m))
    }

    fn put(&mut self, i: u32) -> Result<(), Step> {
        let top = self.top()?;
        if self.memo.len() >= MAX_MEMO && !self.memo.contains_key(&i) {
            return Err(msg(format!("more than {MAX_MEMO} memo entries")));
        }
        self.memo.insert(i, top);
        Ok(())
    }

    fn get(&mut self, i: u32) -> Result<(), Step> {
        let id = *self.memo.get(&i).ok_or_else(|| msg(format!("memo entry {i} was never stored")))?;
        self.push_id(id)
    }

    fn list_mut(&mut self, id: Id) -> Result<&mut Vec<Id>, Step> {
        match &mut self.objs[id] {
            Obj::List(v) => Ok(v),
            _ => Err(msg("appending to something that is not a list")),
        }
    }

    fn dict_mut(&mut self, id: Id) -> Result<&mut Vec<(Id, Id)>, Step> {
        match &mut self.objs[id] {
            Obj::Dict(v) => Ok(v),
            _ => Err(msg("setting an item of something that is not a dict")),
        }
    }

    /// Walks the result depth-first in insertion order, naming each leaf by its dotted path.
    fn flatten(&self, id: Id, name: String, depth: usize, out: &mut Flat) -> Result<()> {
        let cx = self.cx;
        if depth > MAX_NESTING {
            return Err(
                cx.err(format!("`{name}` is nested more than {MAX_NESTING} levels deep, or contains itself"), RESAVE)
            );
        }
        if out.budget == 0 {
            return Err(
                cx.err(format!("holds more than {VISIT_BUDGET} values (counting shared ones each time)"), RESAVE)
            );
        }
        out.budget -= 1;
        // Every name made is charged before it is made: the child's name is this one, a dot and the key.
        let join = |key: &str, out: &mut Flat| -> Result<String> {
            out.spend(cx, name.len() + 1 + key.len())?;
            Ok(if name.is_empty() { key.to_string() } else { format!("{name}.{key}") })
        };
        match &self.objs[id] {
            Obj::Dict(items) if !items.is_empty() => {
                for &(k, v) in items {
                    let child = match &self.objs[k] {
                        Obj::Str(s) => join(s, out)?,
                        Obj::Int(i) => join(&i.to_string(), out)?,
                        _ => {
                            return Err(cx.err(
                                format!("`{name}` has a key that is {}, not a string or integer", self.what(k)),
                                RESAVE,
                            ))
                        }
                    };
                    self.flatten(v, child, depth + 1, out)?;
                }
            }
            Obj::List(items) | Obj::Tuple(items) if !items.is_empty() => {
                for (i, &v) in items.iter().enumerate() {
                    let child = join(&i.to_string(), out)?;
                    self.flatten(v, child, depth + 1, out)?;
                }
            }
            Obj::Tensor(t) => {
                out.spend(cx, t.key.len() + 16 * (t.shape.len() + t.strides.len()))?;
                out.tensors.push((name, (**t).clone()))
            }
            // An empty top-level dict is an empty checkpoint, not an entry.
            Obj::Dict(_) if depth == 0 => {}
            o => {
                // Describing a string reads all of it (to count its characters).
                out.spend(cx, if let Obj::Str(s) = o { s.len() } else { 0 })?;
                let d = describe(o);
                out.spend(cx, d.len())?;
                out.other.push((name, d))
            }
        }
        Ok(())
    }
}

/// Errors inside an opcode: `Msg` gets the opcode and byte position added, `Err` is final.
enum Step {
    Msg(String),
    Err(LoadError),
}

fn msg(m: impl Into<String>) -> Step {
    Step::Msg(m.into())
}

fn underflow() -> Step {
    msg("stack underflow")
}

fn op_hex(op: u8) -> String {
    format!("0x{op:02x}")
}

fn pairs(items: Vec<Id>) -> Result<Vec<(Id, Id)>, Step> {
    if !items.len().is_multiple_of(2) {
        return Err(msg("an odd number of keys and values"));
    }
    Ok(items.chunks_exact(2).map(|c| (c[0], c[1])).collect())
}

/// The pickle bytes, read forward; reads past the end fail.
struct Input<'d> {
    data: &'d [u8],
    pos: usize,
}

impl<'d> Input<'d> {
    fn take(&mut self, n: usize) -> Result<&'d [u8], Step> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        let end = end.ok_or_else(|| msg("the pickle ends inside its argument"))?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], Step> {
        let mut a = [0; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn u8(&mut self) -> Result<u8, Step> {
        Ok(self.array::<1>()?[0])
    }
    fn u16(&mut self) -> Result<u16, Step> {
        Ok(u16::from_le_bytes(self.array()?))
    }
    fn u32(&mut self) -> Result<u32, Step> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    fn u64(&mut self) -> Result<u64, Step> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    /// GLOBAL's newline-terminated arguments.
    fn line(&mut self) -> Result<String, Step> {
        let rest = &self.data[self.pos..];
        let n = rest.iter().position(|&c| c == b'\n').ok_or_else(|| msg("the pickle ends inside a global's name"))?;
        self.pos += n + 1;
        Ok(String::from_utf8_lossy(&rest[..n]).into_owned())
    }
}

/// A plain value as `other_entries` reports it.
fn describe(o: &Obj) -> String {
    match o {
        Obj::None => "None".into(),
        Obj::Bool(b) => format!("bool {b}"),
        Obj::Int(i) => format!("int {i}"),
        Obj::BigInt(n) => format!("int ({n} bytes)"),
        Obj::Float(f) => format!("float {f:?}"),
        Obj::Str(s) if s.chars().count() > 80 => {
            format!("str {:?}... ({} chars)", s.chars().take(80).collect::<String>(), s.chars().count())
        }
        Obj::Str(s) => format!("str {s:?}"),
        Obj::Bytes(n) => format!("bytes ({n})"),
        // Non-empty containers are flattened, never described.
        Obj::Tuple(_) => "empty tuple".into(),
        Obj::List(_) => "empty list".into(),
        Obj::Dict(_) => "empty dict".into(),
        Obj::Global(g) => g.describe(),
        Obj::Storage(s) => format!("storage `{}` of {}", s.key, s.dtype.name()),
        Obj::Tensor(_) => "tensor".into(),
    }
}
