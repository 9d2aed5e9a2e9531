//! The flags the model bench programs (`spec_cost`, `spec_step`) share: the model files,
//! threads, the kernel switches and the table's output file, parsed and applied once.

use crate::latency::pair;
use m2tok_runtime::vla::PolicyOptions;
use m2tok_weights::cli::{self, Parser, UsageError};
use std::path::PathBuf;

/// `--model NAME=FILE.gguf ... [--threads 2] [--no-int8] [--no-amx] [--no-bf16-dot]
/// [--out FILE.md]`.
pub struct ModelFlags {
    /// (name, file) per `--model`, in order.
    pub models: Vec<(String, PathBuf)>,
    /// Policy threads.
    pub threads: usize,
    /// int8 activations for Q8_0/Q4_0 decode products.
    pub int8: bool,
    /// AMX products where the CPU has them.
    pub amx: bool,
    /// AVX-512 BF16 products of BF16 weights where the CPU has them.
    pub bf16_dot: bool,
    /// Where the table is also written.
    pub out: Option<PathBuf>,
}

impl Default for ModelFlags {
    fn default() -> Self {
        ModelFlags {
            models: Vec::new(),
            threads: 2,
            int8: true,
            amx: true,
            bf16_dot: true,
            out: None,
        }
    }
}

impl ModelFlags {
    /// Whether `--flag` is one of these.
    pub fn has(flag: &str) -> bool {
        matches!(
            flag,
            "model" | "threads" | "no-int8" | "no-amx" | "no-bf16-dot" | "out"
        )
    }

    /// Reads `--flag` (one [`ModelFlags::has`] accepts) and its value, if it takes one.
    pub fn set(&mut self, flag: &str, p: &mut Parser) -> Result<(), UsageError> {
        match flag {
            "model" => self.models.push(pair(p, "--model")?),
            "threads" => self.threads = cli::positive(p, "--threads")?,
            "no-int8" => self.int8 = false,
            "no-amx" => self.amx = false,
            "no-bf16-dot" => self.bf16_dot = false,
            "out" => self.out = Some(PathBuf::from(cli::string(p, "--out")?)),
            other => return Err(UsageError(format!("--{other} is not a model bench flag"))),
        }
        Ok(())
    }

    /// The usage error of no `--model`, after parsing.
    pub fn check(&self) -> Result<(), UsageError> {
        crate::require_models(&self.models)
    }

    /// Policy options with these threads and kernel switches, the rest default.
    pub fn policy_options(&self) -> PolicyOptions {
        PolicyOptions {
            threads: self.threads,
            amx: self.amx,
            bf16_dot: self.bf16_dot,
            int8_activations: self.int8,
            ..PolicyOptions::default()
        }
    }

    /// Writes `table` to `--out`, if given.
    pub fn write_out(&self, table: &str) -> Result<(), String> {
        match &self.out {
            Some(path) => {
                std::fs::write(path, table).map_err(|e| format!("{}: {e}", path.display()))
            }
            None => Ok(()),
        }
    }
}
