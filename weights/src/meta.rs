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
