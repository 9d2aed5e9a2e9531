//! Typed reads of metadata values with errors naming the key.

use crate::error::{Result, WeightsError};
use crate::gguf::{Gguf, Value, ValueType};

/// Typed access to a header's metadata.
pub trait MetaRead {
    /// The raw value of `key`.
    fn value(&self, key: &str) -> Result<&Value>;

    /// A non-negative integer that fits `usize` and is at most `max`.
    fn usize_at_most(&self, key: &str, max: usize) -> Result<usize> {
        let v = self.value(key)?;
        match v.as_u64() {
            Some(x) if x <= max as u64 => Ok(x as usize),
            _ => Err(wrong(key, &format!("integer in 0..={max}"), v)),
        }
    }
    /// A positive integer at most 2^32.
    fn dim(&self, key: &str) -> Result<usize> {
        let x = self.usize_at_most(key, 1 << 32)?;
        if x == 0 {
            return Err(wrong(key, "positive integer", self.value(key)?));
        }
        Ok(x)
    }
    /// An integer id (token id), at most u32::MAX.
    fn id(&self, key: &str) -> Result<u32> {
        Ok(self.usize_at_most(key, u32::MAX as usize)? as u32)
    }
    /// A finite float.
    fn float(&self, key: &str) -> Result<f32> {
        let v = self.value(key)?;
        match v.as_f64() {
            Some(x) if x.is_finite() => Ok(x as f32),
            _ => Err(wrong(key, "finite float", v)),
        }
    }
    /// A string.
    fn string(&self, key: &str) -> Result<&str> {
        let v = self.value(key)?;
        v.as_str().ok_or_else(|| wrong(key, "string", v))
    }
    /// A bool.
    fn boolean(&self, key: &str) -> Result<bool> {
        let v = self.value(key)?;
        v.as_bool().ok_or_else(|| wrong(key, "bool", v))
    }
    /// An array of positive integers (at most 16 of them).
    fn dims(&self, key: &str) -> Result<Vec<usize>> {
        let v = self.value(key)?;
        let items = v.as_array().filter(|a| !a.is_empty() && a.len() <= 16);
        let items = items.ok_or_else(|| wrong(key, "array of 1 to 16 dimensions", v))?;
        items
            .iter()
            .map(|x| {
                x.as_u64()
                    .filter(|&d| d > 0 && d <= 1 << 32)
                    .map(|d| d as usize)
            })
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| wrong(key, "array of positive integers", v))
    }
    /// An array of finite floats (at most 16).
    fn floats(&self, key: &str) -> Result<Vec<f32>> {
        let v = self.value(key)?;
        let items = v
            .as_array()
            .filter(|a| a.len() <= 16)
            .ok_or_else(|| wrong(key, "array of floats", v))?;
        items
            .iter()
            .map(|x| x.as_f64().filter(|f| f.is_finite()).map(|f| f as f32))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| wrong(key, "array of finite floats", v))
    }
}

fn wrong(key: &str, expected: &str, found: &Value) -> WeightsError {
    WeightsError::WrongKey {
        key: key.to_string(),
        expected: expected.to_string(),
        found: found.summary(),
    }
}

impl MetaRead for Gguf {
    fn value(&self, key: &str) -> Result<&Value> {
        self.get(key)
            .ok_or_else(|| WeightsError::MissingKey(key.to_string()))
    }
}

/// An array value of u32 dimensions.
pub fn dims_value(d: &[usize]) -> Value {
    Value::Array(
        ValueType::U32,
        d.iter().map(|&x| Value::U32(x as u32)).collect(),
    )
}

/// An array value of f32.
pub fn floats_value(f: &[f32]) -> Value {
    Value::Array(ValueType::F32, f.iter().map(|&x| Value::F32(x)).collect())
}

/// How one kind of config value is read from and written to a header: the one row per
/// value type behind [`config_keys!`].
pub trait KeyKind {
    /// The Rust value.
    type T;
    /// Reads and checks `key`.
    fn read(h: &impl MetaRead, key: &str) -> Result<Self::T>;
    /// The stored form of `v`.
    fn write(v: &Self::T) -> Value;
}

/// Value kinds of config keys.
pub mod kinds {
    use super::{KeyKind, MetaRead, Value, dims_value, floats_value};
    use crate::error::Result;

    /// A positive integer at most 2^32, stored as u32.
    pub struct Dim;
    /// A non-negative integer at most `MAX`, stored as u32.
    pub struct AtMost<const MAX: usize>;
    /// A token id, stored as u32.
    pub struct Id;
    /// A finite float, stored as f32.
    pub struct Float;
    /// A bool.
    pub struct Flag;
    /// 1 to 16 positive integers, stored as a u32 array.
    pub struct Dims;
    /// Up to 16 finite floats, stored as an f32 array.
    pub struct Floats;

    impl KeyKind for Dim {
        type T = usize;
        fn read(h: &impl MetaRead, key: &str) -> Result<usize> {
            h.dim(key)
        }
        fn write(v: &usize) -> Value {
            Value::U32(*v as u32)
        }
    }
    impl<const MAX: usize> KeyKind for AtMost<MAX> {
        type T = usize;
        fn read(h: &impl MetaRead, key: &str) -> Result<usize> {
            h.usize_at_most(key, MAX)
        }
        fn write(v: &usize) -> Value {
            Value::U32(*v as u32)
        }
    }
    impl KeyKind for Id {
        type T = u32;
        fn read(h: &impl MetaRead, key: &str) -> Result<u32> {
            h.id(key)
        }
        fn write(v: &u32) -> Value {
            Value::U32(*v)
        }
    }
    impl KeyKind for Float {
        type T = f32;
        fn read(h: &impl MetaRead, key: &str) -> Result<f32> {
            h.float(key)
        }
        fn write(v: &f32) -> Value {
            Value::F32(*v)
        }
    }
    impl KeyKind for Flag {
        type T = bool;
        fn read(h: &impl MetaRead, key: &str) -> Result<bool> {
            h.boolean(key)
        }
        fn write(v: &bool) -> Value {
            Value::Bool(*v)
        }
    }
    impl KeyKind for Dims {
        type T = Vec<usize>;
        fn read(h: &impl MetaRead, key: &str) -> Result<Vec<usize>> {
            h.dims(key)
        }
        fn write(v: &Vec<usize>) -> Value {
            dims_value(v)
        }
    }
    impl KeyKind for Floats {
        type T = Vec<f32>;
        fn read(h: &impl MetaRead, key: &str) -> Result<Vec<f32>> {
            h.floats(key)
        }
        fn write(v: &Vec<f32>) -> Value {
            floats_value(v)
        }
    }
}

/// Declares a config struct whose fields are header keys: each field names its key
/// (under the struct's prefix) and its [`KeyKind`], and the macro writes the struct,
/// `KEYS` (every full key name), `write` and `read`. `read` then calls the config's own
/// `validate` (checks across fields, hand-written); `derived { method = "key" }` values
/// are written too, so that readers need not know the derivation, and a file whose stored
/// value disagrees with the geometry is refused.
macro_rules! config_keys {
    (
        $(#[$meta:meta])*
        $vis:vis struct $name:ident under $prefix:literal
        $(derived { $($dfn:ident = $dkey:literal),* $(,)? })?
        {
            $( $(#[$fmeta:meta])* $field:ident : $kind:ty = $key:literal ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        $vis struct $name {
            $( $(#[$fmeta])* pub $field: <$kind as $crate::meta::KeyKind>::T, )*
        }

        impl $name {
            /// Every header key of this config, in field order (derived values last).
            pub const KEYS: &'static [&'static str] = &[
                $(concat!($prefix, ".", $key),)*
                $($(concat!($prefix, ".", $dkey),)*)?
            ];

            /// Writes every field under its key, then the derived values.
            pub fn write(&self, w: &mut $crate::gguf::GgufWriter) {
                $(
                    w.set(
                        concat!($prefix, ".", $key),
                        <$kind as $crate::meta::KeyKind>::write(&self.$field),
                    );
                )*
                $($(
                    w.set(
                        concat!($prefix, ".", $dkey),
                        $crate::gguf::Value::U32(self.$dfn() as u32),
                    );
                )*)?
            }

            /// Reads every field from its key (types and ranges checked per key), then
            /// validates the whole and compares the stored derived values.
            pub fn read(h: &impl $crate::meta::MetaRead) -> $crate::error::Result<Self> {
                let c = $name {
                    $( $field: <$kind as $crate::meta::KeyKind>::read(h, concat!($prefix, ".", $key))?, )*
                };
                c.validate()?;
                $($(
                    let key = concat!($prefix, ".", $dkey);
                    let (stored, derived) = (h.usize_at_most(key, 1 << 32)?, c.$dfn());
                    if stored != derived {
                        return Err($crate::error::WeightsError::input(
                            stringify!($name),
                            format!("{key} is {stored} but the geometry gives {derived}"),
                        ));
                    }
                )*)?
                Ok(c)
            }
        }
    };
}

pub(crate) use config_keys;
