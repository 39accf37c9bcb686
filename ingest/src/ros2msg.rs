//! ROS 2 messages decoded from their schema text: the `ros2msg` definitions an MCAP channel
//! carries (the root message, then every dependency after a `====` line as `MSG: pkg/Name`) and
//! CDR payloads (XCDR1 as ROS 2's DDS middlewares write it: a 4-byte encapsulation header, then
//! little- or big-endian fields, each primitive aligned to its size from the end of the header).
//!
//! Any message built of primitives, strings, fixed / bounded / unbounded arrays and nested types
//! decodes, so `sensor_msgs/msg/JointState`, `Image`, `CompressedImage`,
//! `std_msgs/msg/Float64MultiArray` or `geometry_msgs/msg/PoseStamped` need no code of their own.
//! Damaged payloads are errors with the field path and offset, never panics.

use std::collections::HashMap;

use serde_json::Value as Json;

/// A decoded value.
#[derive(Clone, Debug, PartialEq)]
pub enum RosValue {
    /// `bool`.
    Bool(bool),
    /// Signed integers.
    Int(i64),
    /// Unsigned integers (`byte`, `char`, `uint*`).
    UInt(u64),
    /// `float32`, `float64`.
    Float(f64),
    /// `string`, `wstring`.
    Str(String),
    /// `uint8[]` / `byte[]` payloads (images), kept as bytes.
    Bytes(Vec<u8>),
    /// Other arrays.
    Array(Vec<RosValue>),
    /// A nested message, fields in definition order.
    Struct(Vec<(String, RosValue)>),
}

impl RosValue {
    /// The field `name` of a struct.
    pub fn get(&self, name: &str) -> Option<&RosValue> {
        match self {
            RosValue::Struct(f) => f.iter().find(|(n, _)| n == name).map(|(_, v)| v),
            _ => None,
        }
    }

    /// Follows a dotted path (`header.stamp.sec`, `position`).
    pub fn path(&self, path: &str) -> Option<&RosValue> {
        path.split('.').try_fold(self, |v, p| v.get(p))
    }

    /// Numbers of a scalar or an array as `f64`.
    pub fn as_f64s(&self) -> Option<Vec<f64>> {
        match self {
            RosValue::Bool(b) => Some(vec![*b as u8 as f64]),
            RosValue::Int(i) => Some(vec![*i as f64]),
            RosValue::UInt(u) => Some(vec![*u as f64]),
            RosValue::Float(f) => Some(vec![*f]),
            RosValue::Bytes(b) => Some(b.iter().map(|&x| x as f64).collect()),
            RosValue::Array(a) => a
                .iter()
                .map(|v| v.as_f64s().filter(|x| x.len() == 1).map(|x| x[0]))
                .collect(),
            _ => None,
        }
    }

    /// From JSON (what JSON-encoded MCAP channels carry): objects become structs, integral
    /// numbers integers, other numbers floats.
    pub fn from_json(v: &Json) -> RosValue {
        match v {
            Json::Null => RosValue::Struct(Vec::new()),
            Json::Bool(b) => RosValue::Bool(*b),
            Json::Number(n) => match (n.as_i64(), n.as_u64()) {
                (Some(i), _) => RosValue::Int(i),
                (None, Some(u)) => RosValue::UInt(u),
                _ => RosValue::Float(n.as_f64().unwrap_or(f64::NAN)),
            },
            Json::String(s) => RosValue::Str(s.clone()),
            Json::Array(a) => RosValue::Array(a.iter().map(RosValue::from_json).collect()),
            Json::Object(o) => RosValue::Struct(
                o.iter()
                    .map(|(k, v)| (k.clone(), RosValue::from_json(v)))
                    .collect(),
            ),
        }
    }

    /// As JSON (bytes as arrays of numbers).
    pub fn to_json(&self) -> Json {
        match self {
            RosValue::Bool(b) => Json::Bool(*b),
            RosValue::Int(i) => Json::from(*i),
            RosValue::UInt(u) => Json::from(*u),
            RosValue::Float(f) => serde_json::Number::from_f64(*f).map_or(Json::Null, Json::Number),
            RosValue::Str(s) => Json::String(s.clone()),
            RosValue::Bytes(b) => Json::Array(b.iter().map(|&x| Json::from(x)).collect()),
            RosValue::Array(a) => Json::Array(a.iter().map(RosValue::to_json).collect()),
            RosValue::Struct(f) => {
                Json::Object(f.iter().map(|(k, v)| (k.clone(), v.to_json())).collect())
            }
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
enum Prim {
    Bool,
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
    Str,
}

#[derive(Clone, Debug, PartialEq)]
enum Ty {
    Prim(Prim),
    Msg(String),
}

#[derive(Clone, Debug, PartialEq)]
enum Len {
    One,
    Fixed(usize),
    Seq,
}

#[derive(Clone, Debug)]
struct FieldDef {
    name: String,
    ty: Ty,
    len: Len,
}

/// A parsed schema: the root message and its dependencies.
#[derive(Clone, Debug)]
pub struct Schema {
    root: String,
    defs: HashMap<String, Vec<FieldDef>>,
}

/// `pkg/msg/Name` and `pkg/Name` are the same type.
fn canonical(name: &str) -> String {
    let parts: Vec<&str> = name.split('/').collect();
    match parts.as_slice() {
        [pkg, "msg", n] => format!("{pkg}/{n}"),
        _ => name.to_string(),
    }
}

fn prim(t: &str) -> Option<Prim> {
    Some(match t {
        "bool" => Prim::Bool,
        "int8" => Prim::I8,
        "uint8" | "byte" | "char" => Prim::U8,
        "int16" => Prim::I16,
        "uint16" => Prim::U16,
        "int32" => Prim::I32,
        "uint32" => Prim::U32,
        "int64" => Prim::I64,
        "uint64" => Prim::U64,
        "float32" => Prim::F32,
        "float64" => Prim::F64,
        "string" | "wstring" => Prim::Str,
        _ if t.starts_with("string<=") || t.starts_with("wstring<=") => Prim::Str,
        _ => return None,
    })
}

impl Schema {
    /// Parses the schema text of a channel whose root type is `name`.
    pub fn parse(name: &str, text: &str) -> Result<Schema, String> {
        let root = canonical(name);
        let mut defs = HashMap::new();
        let mut current = root.clone();
        let mut fields: Vec<FieldDef> = Vec::new();
        let pkg_of = |n: &str| n.split('/').next().unwrap_or("").to_string();
        for raw in text.lines() {
            let line = raw.split('#').next().unwrap_or("").trim();
            if raw.starts_with("====") {
                defs.insert(std::mem::take(&mut current), std::mem::take(&mut fields));
                continue;
            }
            if line.is_empty() {
                continue;
            }
            if let Some(n) = line.strip_prefix("MSG:") {
                current = canonical(n.trim());
                continue;
            }
            let mut tok = line.split_whitespace();
            let (Some(t), Some(fname)) = (tok.next(), tok.next()) else {
                return Err(format!("cannot read the line {raw:?} of {current}"));
            };
            if fname.contains('=') || tok.clone().next().is_some_and(|x| x.starts_with('=')) {
                continue; // a constant
            }
            let (base, len) = match t.find('[') {
                Some(i) => {
                    let Some(inner) = t[i + 1..].strip_suffix(']') else {
                        return Err(format!("bad array type in {raw:?} (no closing ])"));
                    };
                    let len = if inner.is_empty() || inner.starts_with("<=") {
                        Len::Seq
                    } else {
                        Len::Fixed(
                            inner
                                .parse()
                                .map_err(|_| format!("bad array size in {raw:?}"))?,
                        )
                    };
                    (&t[..i], len)
                }
                None => (t, Len::One),
            };
            let ty = match prim(base) {
                Some(p) => Ty::Prim(p),
                None if base == "Header" => Ty::Msg("std_msgs/Header".into()),
                None if base.contains('/') => Ty::Msg(canonical(base)),
                None => Ty::Msg(format!("{}/{base}", pkg_of(&current))),
            };
            fields.push(FieldDef {
                name: fname.to_string(),
                ty,
                len,
            });
        }
        defs.insert(current, fields);
        let s = Schema { root, defs };
        s.check(&s.root, 0, &mut std::collections::HashSet::new())?;
        Ok(s)
    }

    /// Every type reachable from `name` is defined and nesting is finite; each type is checked
    /// once (`done`), so a schema whose types share sub-types many times over stays linear.
    fn check<'a>(
        &'a self,
        name: &'a str,
        depth: usize,
        done: &mut std::collections::HashSet<&'a str>,
    ) -> Result<(), String> {
        if depth > 64 {
            return Err(format!(
                "{name}: the definition nests too deeply (recursive?)"
            ));
        }
        if done.contains(name) {
            return Ok(());
        }
        let f = self
            .defs
            .get(name)
            .ok_or_else(|| format!("the schema does not define {name}"))?;
        for fd in f {
            if let Ty::Msg(m) = &fd.ty {
                self.check(m, depth + 1, done)?;
            }
        }
        done.insert(name);
        Ok(())
    }

    /// Decodes one CDR payload.
    pub fn decode(&self, data: &[u8]) -> Result<RosValue, String> {
        if data.len() < 4 {
            return Err(format!(
                "{} bytes: too short for the CDR encapsulation header",
                data.len()
            ));
        }
        let little = match (data[0], data[1]) {
            (0, 1) | (0, 3) => true,
            (0, 0) | (0, 2) => false,
            (a, b) => return Err(format!("unknown CDR encapsulation {a:#04x} {b:#04x}")),
        };
        let mut r = Reader {
            buf: &data[4..],
            pos: 0,
            little,
        };
        self.read_msg(&self.root, &mut r, &self.root)
    }

    fn read_msg(&self, name: &str, r: &mut Reader, path: &str) -> Result<RosValue, String> {
        let mut out = Vec::new();
        if self.defs[name].is_empty() {
            // rosidl gives a message without fields (constants only) one dummy byte,
            // `uint8 structure_needs_at_least_one_member`
            r.fixed::<1>(path)?;
            return Ok(RosValue::Struct(out));
        }
        for f in &self.defs[name] {
            let p = format!("{path}.{}", f.name);
            let v = match f.len {
                Len::One => self.read_one(&f.ty, r, &p)?,
                Len::Fixed(n) => self.read_many(&f.ty, n, r, &p)?,
                Len::Seq => {
                    let n = r.u32(&p)? as usize;
                    self.read_many(&f.ty, n, r, &p)?
                }
            };
            out.push((f.name.clone(), v));
        }
        Ok(RosValue::Struct(out))
    }

    fn read_many(&self, ty: &Ty, n: usize, r: &mut Reader, p: &str) -> Result<RosValue, String> {
        if *ty == Ty::Prim(Prim::U8) {
            return r.take(n, p).map(|b| RosValue::Bytes(b.to_vec()));
        }
        if n > r.buf.len() {
            return Err(format!(
                "{p}: {n} elements announced with {} bytes left",
                r.buf.len() - r.pos.min(r.buf.len())
            ));
        }
        (0..n)
            .map(|_| self.read_one(ty, r, p))
            .collect::<Result<_, _>>()
            .map(RosValue::Array)
    }

    fn read_one(&self, ty: &Ty, r: &mut Reader, p: &str) -> Result<RosValue, String> {
        Ok(match ty {
            Ty::Msg(m) => self.read_msg(m, r, p)?,
            Ty::Prim(k) => match k {
                Prim::Bool => RosValue::Bool(r.fixed::<1>(p)?[0] != 0),
                Prim::I8 => RosValue::Int(r.fixed::<1>(p)?[0] as i8 as i64),
                Prim::U8 => RosValue::UInt(r.fixed::<1>(p)?[0] as u64),
                Prim::I16 => RosValue::Int(r.int::<2>(p)? as i16 as i64),
                Prim::U16 => RosValue::UInt(r.int::<2>(p)? as u16 as u64),
                Prim::I32 => RosValue::Int(r.int::<4>(p)? as i32 as i64),
                Prim::U32 => RosValue::UInt(r.int::<4>(p)? as u32 as u64),
                Prim::I64 => RosValue::Int(r.int::<8>(p)? as i64),
                Prim::U64 => RosValue::UInt(r.int::<8>(p)?),
                Prim::F32 => RosValue::Float(f32::from_bits(r.int::<4>(p)? as u32) as f64),
                Prim::F64 => RosValue::Float(f64::from_bits(r.int::<8>(p)?)),
                Prim::Str => {
                    let n = r.u32(p)? as usize;
                    let b = r.take(n, p)?;
                    let b = b.strip_suffix(&[0]).unwrap_or(b);
                    RosValue::Str(String::from_utf8_lossy(b).into_owned())
                }
            },
        })
    }
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, p: &str) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| {
                format!(
                    "{p}: needs {n} bytes at offset {}, the payload has {}",
                    self.pos + 4,
                    self.buf.len() + 4
                )
            })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn fixed<const N: usize>(&mut self, p: &str) -> Result<[u8; N], String> {
        self.pos = self.pos.div_ceil(N) * N;
        let s = self.take(N, p)?;
        Ok(s.try_into().expect("N bytes"))
    }

    fn int<const N: usize>(&mut self, p: &str) -> Result<u64, String> {
        let b = self.fixed::<N>(p)?;
        let mut v = 0u64;
        for i in 0..N {
            let byte = if self.little { b[N - 1 - i] } else { b[i] };
            v = (v << 8) | byte as u64;
        }
        Ok(v)
    }

    fn u32(&mut self, p: &str) -> Result<u32, String> {
        self.int::<4>(p).map(|v| v as u32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const JOINT_STATE: &str = "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n================================================================================\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";

    #[test]
    fn joint_state_by_hand() {
        // CDR LE: header, stamp(sec=7, nanosec=9), frame_id "b", name ["j"], position [1.5]
        let mut d = vec![0u8, 1, 0, 0];
        d.extend(7i32.to_le_bytes());
        d.extend(9u32.to_le_bytes());
        d.extend(2u32.to_le_bytes());
        d.extend(b"b\0");
        d.extend([0, 0]); // align to 4
        d.extend(1u32.to_le_bytes());
        d.extend(2u32.to_le_bytes());
        d.extend(b"j\0");
        d.extend([0, 0]);
        d.extend(1u32.to_le_bytes()); // the count ends at offset 32: the float64 is aligned
        d.extend(1.5f64.to_le_bytes());
        d.extend(0u32.to_le_bytes());
        d.extend(0u32.to_le_bytes());
        let s = Schema::parse("sensor_msgs/msg/JointState", JOINT_STATE).unwrap();
        let v = s.decode(&d).unwrap();
        assert_eq!(v.path("header.stamp.sec"), Some(&RosValue::Int(7)));
        assert_eq!(v.path("header.frame_id"), Some(&RosValue::Str("b".into())));
        assert_eq!(v.path("position").unwrap().as_f64s(), Some(vec![1.5]));
        assert_eq!(
            v.path("name"),
            Some(&RosValue::Array(vec![RosValue::Str("j".into())]))
        );
        // truncated: an error with the field path, not a panic
        let e = s.decode(&d[..30]).unwrap_err();
        assert!(e.contains("position"), "{e}");
        assert!(Schema::parse("a/B", "Missing thing").is_err());
    }
}
