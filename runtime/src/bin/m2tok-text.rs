//! `m2tok-text`: tokenize instruction text as the policy does.
//!
//! usage: m2tok-text (TOKENIZER.json | MODEL.gguf) < LINES   prints one JSON id list per line
//! Each input line is one text; `\n` inside a line stands for a newline.

use m2tok_runtime::RuntimeError;
use m2tok_runtime::text::TextTokenizer;
use m2tok_weights::cli::{self, Command, Parser, UsageError};
use std::io::{BufRead, Write};
use std::process::ExitCode;

const USAGE: &str = "usage: m2tok-text (TOKENIZER.json | MODEL.gguf) < LINES
  prints one JSON list of token ids per input line; `\\n` inside a line stands for a newline
  m2tok-text --help";

fn parse(p: &mut Parser) -> Result<Command<String>, UsageError> {
    cli::one_positional(p, "TOKENIZER.json or MODEL.gguf")
}

fn main() -> ExitCode {
    cli::main("m2tok-text", USAGE, parse, run)
}

fn run(path: String) -> Result<(), RuntimeError> {
    let tok = if path.ends_with(".gguf") {
        m2tok_weights::ModelFile::open(&path)
            .map_err(RuntimeError::from)
            .and_then(|f| TextTokenizer::from_model_file(&f))?
    } else {
        std::fs::read_to_string(&path)
            .map_err(|e| RuntimeError::from(m2tok_weights::WeightsError::io(&path, e)))
            .and_then(|t| TextTokenizer::from_json(&t))?
    };
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    for line in std::io::stdin().lock().lines() {
        let Ok(line) = line else { break };
        let text = line.replace("\\n", "\n");
        let ids = tok.encode(&text)?;
        let list: Vec<String> = ids.iter().map(|i| i.to_string()).collect();
        let _ = writeln!(out, "[{}]", list.join(","));
    }
    Ok(())
}
