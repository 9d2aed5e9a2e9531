//! `m2tok-text`: tokenize instruction text as the policy does.
//!
//! usage: m2tok-text (TOKENIZER.json | MODEL.gguf) < LINES   prints one JSON id list per line
//! Each input line is one text; `\n` inside a line stands for a newline.

use m2tok_runtime::text::TextTokenizer;
use std::io::{BufRead, Write};
use std::process::ExitCode;

fn main() -> ExitCode {
    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: m2tok-text (TOKENIZER.json | MODEL.gguf) < LINES");
        return ExitCode::FAILURE;
    };
    let tok = if path.ends_with(".gguf") {
        m2tok_weights::ModelFile::open(&path)
            .map_err(m2tok_runtime::RuntimeError::from)
            .and_then(|f| TextTokenizer::from_model_file(&f))
    } else {
        std::fs::read_to_string(&path)
            .map_err(|e| m2tok_runtime::RuntimeError::WrongModel(format!("{path}: {e}")))
            .and_then(|t| TextTokenizer::from_json(&t))
    };
    let tok = match tok {
        Ok(t) => t,
        Err(e) => {
            eprintln!("m2tok-text: {e}");
            return ExitCode::FAILURE;
        }
    };
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    for line in std::io::stdin().lock().lines() {
        let Ok(line) = line else { break };
        let text = line.replace("\\n", "\n");
        match tok.encode(&text) {
            Ok(ids) => {
                let list: Vec<String> = ids.iter().map(|i| i.to_string()).collect();
                let _ = writeln!(out, "[{}]", list.join(","));
            }
            Err(e) => {
                eprintln!("m2tok-text: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    ExitCode::SUCCESS
}
