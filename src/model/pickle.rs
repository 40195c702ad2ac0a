//! The pickle of a torch zip checkpoint, read as data. No code runs (GLOBAL only names a
//! class, REDUCE only records a call), and no input can make it panic, recurse or allocate
//! without bound: values live in one arena and refer to each other by index (a memo GET
//! shares, never clones, so a few bytes of pickle cannot duplicate megabytes), the VM is a
//! loop, every length and index is checked against what was read, and the input and the arena
//! have fixed caps. We write it rather than use candle's reader because crafted files made
//! that one panic (short REDUCE/BUILD tuples), overflow its stack (deep nesting) and exhaust
//! memory (memo duplication), and none of that can be prevented from outside it.

use std::collections::HashMap;

/// Largest `data.pkl` accepted: the 200M checkpoint's is well under 1 MiB.
pub const MAX_PICKLE_BYTES: usize = 16 << 20;
/// Most values (and container entries) one pickle may build.
pub const MAX_VALUES: usize = 4_000_000;
/// How deep the readers that walk the result follow containers.
pub const MAX_DEPTH: usize = 64;

/// Index of a value in the arena.
pub type Id = usize;

#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer wider than 64 bits (only its size is kept).
    BigInt(usize),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    List(Vec<Id>),
    Tuple(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    Set(Vec<Id>),
    /// `module.name`, never imported.
    Global {
        module: String,
        name: String,
    },
    /// What REDUCE / NEWOBJ would have built: the callable, its argument tuple, and whatever
    /// SETITEMS / APPENDS / BUILD later added to it (an `OrderedDict` keeps its entries here).
    Object {
        callable: Id,
        args: Id,
        items: Vec<(Id, Id)>,
        list: Vec<Id>,
        state: Option<Id>,
    },
    /// A BINPERSID reference (torch's storage tuples).
    PersId(Id),
}

/// A parsed pickle: the arena and the value STOP returned.
#[derive(Debug)]
pub struct Pickle {
    values: Vec<Value>,
    pub root: Id,
}

/// Why a pickle was refused, with the byte offset of the opcode at fault.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what} (pickle byte {at})")]
pub struct PickleError {
    pub at: usize,
    pub what: String,
}

struct Vm<'a> {
    data: &'a [u8],
    pos: usize,
    op_at: usize,
    values: Vec<Value>,
    stack: Vec<Id>,
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
    entries: usize,
}

impl<'a> Vm<'a> {
    fn err(&self, what: impl Into<String>) -> PickleError {
        PickleError {
            at: self.op_at,
            what: what.into(),
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| self.err(format!("needs {n} more bytes than the pickle has")))?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn le(&mut self, n: usize) -> Result<u64, PickleError> {
        let b = self.take(n)?;
        let mut v = 0u64;
        for (i, &x) in b.iter().enumerate() {
            v |= u64::from(x) << (8 * i);
        }
        Ok(v)
    }

    fn len(&mut self, n: usize) -> Result<usize, PickleError> {
        let v = self.le(n)?;
        usize::try_from(v).map_err(|_| self.err("length too large"))
    }

    fn line(&mut self) -> Result<String, PickleError> {
        let rest = &self.data[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| self.err("unterminated line"))?;
        let s = std::str::from_utf8(&rest[..n])
            .map_err(|_| self.err("a name that is not UTF-8"))?
            .to_string();
        self.pos += n + 1;
        Ok(s)
    }

    fn text(&mut self, n: usize) -> Result<String, PickleError> {
        let b = self.take(n)?;
        std::str::from_utf8(b)
            .map(str::to_string)
            .map_err(|_| self.err("a string that is not UTF-8"))
    }

    fn count(&mut self, n: usize) -> Result<(), PickleError> {
        self.entries = self.entries.saturating_add(n);
        if self.entries > MAX_VALUES {
            return Err(self.err(format!("more than {MAX_VALUES} values")));
        }
        Ok(())
    }

    fn push(&mut self, v: Value) -> Result<(), PickleError> {
        self.count(1)?;
        self.values.push(v);
        self.stack.push(self.values.len() - 1);
        Ok(())
    }

    fn pop(&mut self) -> Result<Id, PickleError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err("pops an empty stack"));
        }
        Ok(self.stack.pop().expect("checked above"))
    }

    fn top(&self) -> Result<Id, PickleError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err("reads an empty stack"));
        }
        Ok(*self.stack.last().expect("checked above"))
    }

    /// Everything above the last MARK, which is removed.
    fn pop_mark(&mut self) -> Result<Vec<Id>, PickleError> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| self.err("no MARK to pop to"))?;
        Ok(self.stack.split_off(m))
    }

    fn pairs(&self, items: Vec<Id>) -> Result<Vec<(Id, Id)>, PickleError> {
        if !items.len().is_multiple_of(2) {
            return Err(self.err("an odd number of dict items"));
        }
        Ok(items.chunks(2).map(|c| (c[0], c[1])).collect())
    }

    fn set_items(&mut self, target: Id, kv: Vec<(Id, Id)>) -> Result<(), PickleError> {
        self.count(kv.len())?;
        match &mut self.values[target] {
            Value::Dict(d) => d.extend(kv),
            Value::Object { items, .. } => items.extend(kv),
            _ => return Err(self.err("SETITEM(S) on something that is not a dict")),
        }
        Ok(())
    }

    fn append(&mut self, target: Id, xs: Vec<Id>) -> Result<(), PickleError> {
        self.count(xs.len())?;
        match &mut self.values[target] {
            Value::List(l) => l.extend(xs),
            Value::Object { list, .. } => list.extend(xs),
            _ => return Err(self.err("APPEND(S) on something that is not a list")),
        }
        Ok(())
    }

    fn memo_put(&mut self, key: u64) -> Result<(), PickleError> {
        let top = self.top()?;
        self.count(1)?;
        self.memo.insert(key, top);
        Ok(())
    }

    fn memo_get(&mut self, key: u64) -> Result<(), PickleError> {
        let id = *self
            .memo
            .get(&key)
            .ok_or_else(|| self.err(format!("memo entry {key} was never stored")))?;
        self.count(1)?;
        self.stack.push(id);
        Ok(())
    }

    fn object(&mut self, callable: Id, args: Id) -> Result<(), PickleError> {
        if !matches!(self.values[args], Value::Tuple(_)) {
            return Err(self.err("a call whose arguments are not a tuple"));
        }
        self.push(Value::Object {
            callable,
            args,
            items: Vec::new(),
            list: Vec::new(),
            state: None,
        })
    }

    fn run(&mut self) -> Result<Id, PickleError> {
        loop {
            self.op_at = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let v = self.u8()?;
                    if v > 5 {
                        return Err(self.err(format!("pickle protocol {v}")));
                    }
                }
                0x95 => {
                    self.take(8)?; // FRAME: a length hint
                }
                b'.' => {
                    let r = self.pop()?;
                    return Ok(r);
                }
                b'(' => {
                    self.count(1)?;
                    self.marks.push(self.stack.len());
                }
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let t = self.top()?;
                    self.count(1)?;
                    self.stack.push(t);
                }
                b'N' => self.push(Value::None)?,
                0x88 => self.push(Value::Bool(true))?,
                0x89 => self.push(Value::Bool(false))?,
                b'J' => {
                    let v = self.le(4)? as u32 as i32;
                    self.push(Value::Int(i64::from(v)))?
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Value::Int(i64::from(v)))?
                }
                b'M' => {
                    let v = self.le(2)?;
                    self.push(Value::Int(v as i64))?
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a {
                        usize::from(self.u8()?)
                    } else {
                        self.len(4)?
                    };
                    let b = self.take(n)?;
                    let v = if n == 0 {
                        Value::Int(0)
                    } else if n <= 8 {
                        let mut x = 0u64;
                        for (i, &c) in b.iter().enumerate() {
                            x |= u64::from(c) << (8 * i);
                        }
                        // Sign-extend from the top byte.
                        let shift = 64 - 8 * n as u32;
                        Value::Int(((x << shift) as i64) >> shift)
                    } else {
                        Value::BigInt(n)
                    };
                    self.push(v)?
                }
                b'G' => {
                    let b = self.take(8)?;
                    let v = f64::from_be_bytes(b.try_into().expect("8 bytes"));
                    self.push(Value::Float(v))?
                }
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        b'X' => self.len(4)?,
                        0x8c => usize::from(self.u8()?),
                        _ => self.len(8)?,
                    };
                    let s = self.text(n)?;
                    self.push(Value::Str(s))?
                }
                b'T' | b'U' | b'B' | b'C' | 0x8e => {
                    let n = match op {
                        b'T' | b'B' => self.len(4)?,
                        b'U' | b'C' => usize::from(self.u8()?),
                        _ => self.len(8)?,
                    };
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(b))?
                }
                b')' => self.push(Value::Tuple(Vec::new()))?,
                b't' => {
                    let xs = self.pop_mark()?;
                    self.push(Value::Tuple(xs))?
                }
                0x85..=0x87 => {
                    let n = usize::from(op - 0x84);
                    let mut xs = Vec::with_capacity(n);
                    for _ in 0..n {
                        xs.push(self.pop()?);
                    }
                    xs.reverse();
                    self.push(Value::Tuple(xs))?
                }
                b']' => self.push(Value::List(Vec::new()))?,
                b'l' => {
                    let xs = self.pop_mark()?;
                    self.push(Value::List(xs))?
                }
                b'a' => {
                    let x = self.pop()?;
                    let t = self.top()?;
                    self.append(t, vec![x])?
                }
                b'e' => {
                    let xs = self.pop_mark()?;
                    let t = self.top()?;
                    self.append(t, xs)?
                }
                b'}' => self.push(Value::Dict(Vec::new()))?,
                b'd' => {
                    let xs = self.pop_mark()?;
                    let kv = self.pairs(xs)?;
                    self.push(Value::Dict(kv))?
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let t = self.top()?;
                    self.set_items(t, vec![(k, v)])?
                }
                b'u' => {
                    let xs = self.pop_mark()?;
                    let kv = self.pairs(xs)?;
                    let t = self.top()?;
                    self.set_items(t, kv)?
                }
                0x8f => self.push(Value::Set(Vec::new()))?,
                0x90 => {
                    let xs = self.pop_mark()?;
                    let t = self.top()?;
                    self.count(xs.len())?;
                    match &mut self.values[t] {
                        Value::Set(s) => s.extend(xs),
                        _ => return Err(self.err("ADDITEMS on something that is not a set")),
                    }
                }
                0x91 => {
                    let xs = self.pop_mark()?;
                    self.push(Value::Set(xs))?
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.push(Value::Global { module, name })?
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Value::Str(m), Value::Str(n)) = (&self.values[module], &self.values[name])
                    else {
                        return Err(self.err("STACK_GLOBAL of something other than two strings"));
                    };
                    let (module, name) = (m.clone(), n.clone());
                    self.push(Value::Global { module, name })?
                }
                b'R' | 0x81 => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    self.object(callable, args)?
                }
                0x92 => {
                    let _kwargs = self.pop()?;
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    self.object(callable, args)?
                }
                b'b' => {
                    let st = self.pop()?;
                    let t = self.top()?;
                    match &mut self.values[t] {
                        Value::Object { state, .. } => *state = Some(st),
                        _ => return Err(self.err("BUILD on something that is not an object")),
                    }
                }
                b'q' => {
                    let k = u64::from(self.u8()?);
                    self.memo_put(k)?
                }
                b'r' => {
                    let k = self.le(4)?;
                    self.memo_put(k)?
                }
                0x94 => {
                    let k = self.memo.len() as u64;
                    self.memo_put(k)?
                }
                b'h' => {
                    let k = u64::from(self.u8()?);
                    self.memo_get(k)?
                }
                b'j' => {
                    let k = self.le(4)?;
                    self.memo_get(k)?
                }
                b'Q' => {
                    let id = self.pop()?;
                    self.push(Value::PersId(id))?
                }
                other => {
                    return Err(self.err(format!(
                        "opcode 0x{other:02x} is not one a torch checkpoint uses"
                    )))
                }
            }
        }
    }
}

impl Pickle {
    /// Parse `data` (at most [`MAX_PICKLE_BYTES`]).
    pub fn parse(data: &[u8]) -> Result<Self, PickleError> {
        if data.len() > MAX_PICKLE_BYTES {
            return Err(PickleError {
                at: 0,
                what: format!(
                    "{} bytes, more than the {MAX_PICKLE_BYTES} a checkpoint's pickle may have",
                    data.len()
                ),
            });
        }
        let mut vm = Vm {
            data,
            pos: 0,
            op_at: 0,
            values: Vec::new(),
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
            entries: 0,
        };
        let root = vm.run()?;
        Ok(Self {
            values: vm.values,
            root,
        })
    }

    pub fn get(&self, id: Id) -> &Value {
        &self.values[id]
    }

    pub fn str(&self, id: Id) -> Option<&str> {
        match self.get(id) {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    pub fn int(&self, id: Id) -> Option<i64> {
        match self.get(id) {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(i64::from(*b)),
            _ => None,
        }
    }

    /// The entries of a dict, or of an object built like one (`OrderedDict`).
    pub fn dict_items(&self, id: Id) -> Option<&[(Id, Id)]> {
        match self.get(id) {
            Value::Dict(d) => Some(d),
            Value::Object { items, .. } if !items.is_empty() || self.is_ordered_dict(id) => {
                Some(items)
            }
            _ => None,
        }
    }

    fn is_ordered_dict(&self, id: Id) -> bool {
        match self.get(id) {
            Value::Object { callable, .. } => matches!(
                self.get(*callable),
                Value::Global { module, name } if module == "collections" && name == "OrderedDict"
            ),
            _ => false,
        }
    }

    /// The value under the string key `key` of a dict (the last one, as Python would keep).
    pub fn dict_get(&self, id: Id, key: &str) -> Option<Id> {
        self.dict_items(id)?
            .iter()
            .rev()
            .find(|(k, _)| self.str(*k) == Some(key))
            .map(|(_, v)| *v)
    }

    /// The elements of a tuple.
    pub fn tuple(&self, id: Id) -> Option<&[Id]> {
        match self.get(id) {
            Value::Tuple(t) => Some(t),
            _ => None,
        }
    }

    /// A tuple of integers (a tensor's size or stride).
    pub fn int_tuple(&self, id: Id) -> Option<Vec<i64>> {
        self.tuple(id)?.iter().map(|&x| self.int(x)).collect()
    }

    /// `module.name` of a GLOBAL.
    pub fn global(&self, id: Id) -> Option<(&str, &str)> {
        match self.get(id) {
            Value::Global { module, name } => Some((module, name)),
            _ => None,
        }
    }

    /// The callable of a REDUCE / NEWOBJ result, as `module.name`, and its arguments.
    pub fn call(&self, id: Id) -> Option<(String, &[Id])> {
        match self.get(id) {
            Value::Object { callable, args, .. } => {
                let (m, n) = self.global(*callable)?;
                Some((format!("{m}.{n}"), self.tuple(*args)?))
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_structures_torch_writes() {
        // {'a': [1, -2, 300, 70000], 'b': (True, None, 1.5), 'c': OrderedDict(x=big)} with memo
        // sharing: pickle.dumps(..., protocol=2) by hand.
        let mut p = vec![0x80, 2, b'}', b'q', 0, b'('];
        p.extend([b'X', 1, 0, 0, 0, b'a', b']', b'q', 1, b'(']);
        p.extend([b'K', 1, b'J', 0xfe, 0xff, 0xff, 0xff, b'M', 0x2c, 0x01]);
        p.extend([0x8a, 3, 0x70, 0x11, 0x01, b'e']);
        p.extend([b'X', 1, 0, 0, 0, b'b', 0x88, b'N', b'G']);
        p.extend(1.5f64.to_be_bytes());
        p.push(0x87);
        p.extend(b"X\x01\x00\x00\x00cccollections\nOrderedDict\n)R");
        p.extend([
            b'X', 1, 0, 0, 0, b'x', 0x8a, 9, 1, 0, 0, 0, 0, 0, 0, 0, 0, b's',
        ]);
        p.extend([b'u', b'h', 1, b'.']);
        // The last GET returns the shared list itself, not a copy.
        let pk = Pickle::parse(&p).unwrap();
        let list = pk.root;
        let Value::List(xs) = pk.get(list) else {
            panic!("{:?}", pk.get(list));
        };
        let ints: Vec<_> = xs.iter().map(|&x| pk.int(x).unwrap()).collect();
        assert_eq!(ints, [1, -2, 300, 70000]);
        // Reparse without the trailing GET to see the dict.
        let mut q = p[..p.len() - 3].to_vec();
        q.push(b'.');
        let pk = Pickle::parse(&q).unwrap();
        let b = pk.dict_get(pk.root, "b").unwrap();
        let t = pk.tuple(b).unwrap();
        assert_eq!(pk.get(t[0]), &Value::Bool(true));
        assert_eq!(pk.get(t[1]), &Value::None);
        assert_eq!(pk.get(t[2]), &Value::Float(1.5));
        let c = pk.dict_get(pk.root, "c").unwrap();
        let x = pk.dict_get(c, "x").unwrap();
        assert_eq!(pk.get(x), &Value::BigInt(9));
        assert_eq!(pk.call(c).unwrap().0, "collections.OrderedDict");
        assert_eq!(pk.dict_get(pk.root, "a"), Some(list_id(&pk)));
    }

    fn list_id(pk: &Pickle) -> Id {
        pk.dict_get(pk.root, "a").unwrap()
    }

    #[test]
    fn negative_long1_sign_extends() {
        let p = [0x80, 2, 0x8a, 2, 0x00, 0xff, b'.'];
        let pk = Pickle::parse(&p).unwrap();
        assert_eq!(pk.int(pk.root), Some(-256));
    }

    fn refused(p: &[u8], what: &str) {
        let e = Pickle::parse(p).unwrap_err();
        assert!(e.what.contains(what), "{e} should say `{what}`");
    }

    #[test]
    fn the_crafted_cases_are_refused_not_panics() {
        // REDUCE / BUILD with too little on the stack, an empty argument tuple's call on a
        // non-global, a short GLOBAL line.
        refused(&[0x80, 2, b')', b'R', b'.'], "empty stack");
        refused(&[0x80, 2, b'b', b'.'], "empty stack");
        refused(&[0x80, 2, b'N', b'N', b'b', b'.'], "not an object");
        refused(&[0x80, 2, b'N', b'N', b'R', b'.'], "not a tuple");
        refused(b"\x80\x02ctorch\n", "unterminated line");
        refused(&[0x80, 2, b'X', 0xff, 0xff, 0xff, 0x7f], "more bytes");
        refused(&[0x80, 2, b'h', 7, b'.'], "never stored");
        refused(&[0x80, 2, b'.'], "empty stack");
        refused(&[0x80, 2, b'N'], "more bytes");
        refused(&[0x80, 2, b'(', b'N', b'N', b'N', b'd', b'.'], "odd number");
        refused(&[0x80, 2, b'i', b'.'], "opcode 0x69");
        refused(&[0x80, 9, b'.'], "protocol 9");
    }

    #[test]
    fn deep_nesting_neither_recurses_nor_overflows() {
        // 200,000 nested lists: EMPTY_LIST then (EMPTY_LIST, APPEND) repeated, each inner list
        // appended to the one below it on the stack.
        let mut p = vec![0x80, 2];
        p.extend(std::iter::repeat_n(b']', 200_000));
        p.extend(std::iter::repeat_n(b'a', 199_999));
        p.push(b'.');
        let pk = Pickle::parse(&p).unwrap();
        assert!(matches!(pk.get(pk.root), Value::List(_)));
        drop(pk); // flat arena: dropping is a loop too
    }

    #[test]
    fn memo_duplication_is_shared_and_capped() {
        // A list put in the memo and fetched into itself a million times per pass: with copies
        // this doubles per pass; here each fetch is one index, and the total is capped.
        let mut p = vec![0x80, 2, b']', b'q', 0];
        for _ in 0..50 {
            p.push(b'(');
            for _ in 0..100_000 {
                p.extend([b'h', 0]);
            }
            p.push(b'e');
        }
        p.push(b'.');
        let e = Pickle::parse(&p).unwrap_err();
        assert!(e.what.contains("more than"), "{e}");
    }

    #[test]
    fn oversized_input_is_refused_before_parsing() {
        let p = vec![b'N'; MAX_PICKLE_BYTES + 1];
        refused(&p, "more than");
    }
}
