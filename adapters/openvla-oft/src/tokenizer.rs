//! The prompt and how it becomes token ids.
//!
//! Checkpoints ship Llama-2's tokenizer as `tokenizer.json`, read by [`HfTokenizer`] (the `tokenizers` crate,
//! as transformers' `LlamaTokenizerFast` runs it). Random-weight models without one (the tiny preset) use
//! [`ByteLevelTokenizer`], a deterministic, dependency-free tokenization, so that the whole pipeline runs
//! from instruction strings.

use crate::config::PromptTokens;
use crate::{Error, Result};

/// OpenVLA's prompt for a task instruction (lower-cased, as its data pipeline does).
pub fn prompt_text(instruction: &str) -> String {
    format!("In: What action should the robot take to {}?\nOut:", instruction.trim().to_lowercase())
}

/// Turns a task instruction into prompt ids that start with BOS.
pub trait PromptTokenizer: Send + Sync {
    /// Short name recorded in saved policies (`byte_level`).
    fn kind(&self) -> &'static str;
    fn encode_prompt(&self, instruction: &str) -> Result<Vec<u32>>;
}

/// BOS, then each UTF-8 byte of the prompt as id `offset + byte`, skipping the ids below `offset` that the
/// special tokens use.
#[derive(Debug, Clone)]
pub struct ByteLevelTokenizer {
    bos: u32,
    offset: u32,
    vocab_size: usize,
}

impl ByteLevelTokenizer {
    /// For a vocabulary of `vocab_size` ≥ `offset + 256` ids whose first `offset` ids are special tokens.
    pub fn new(tokens: &PromptTokens, vocab_size: usize) -> Result<Self> {
        let offset = [tokens.bos_token_id, tokens.stop_token_id, tokens.pad_token_id]
            .into_iter()
            .chain(tokens.prompt_suffix_token_id)
            .max()
            .unwrap_or(0)
            + 1;
        if vocab_size < offset as usize + 256 {
            return Err(Error::Config(format!(
                "a byte-level tokenizer needs {} ids, the vocabulary has {vocab_size}",
                offset as usize + 256
            )));
        }
        Ok(Self { bos: tokens.bos_token_id, offset, vocab_size })
    }

    pub fn vocab_size(&self) -> usize {
        self.vocab_size
    }
}

impl PromptTokenizer for ByteLevelTokenizer {
    fn kind(&self) -> &'static str {
        "byte_level"
    }

    fn encode_prompt(&self, instruction: &str) -> Result<Vec<u32>> {
        let text = prompt_text(instruction);
        Ok(std::iter::once(self.bos).chain(text.bytes().map(|b| self.offset + b as u32)).collect())
    }
}

/// A Hugging Face `tokenizer.json`; encodes with its special tokens (Llama's post-processor prepends `<s>`).
pub struct HfTokenizer {
    path: std::path::PathBuf,
    inner: tokenizers::Tokenizer,
}

impl HfTokenizer {
    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        if !path.is_file() {
            return Err(Error::Checkpoint(format!("{}: missing (the checkpoint's tokenizer)", path.display())));
        }
        let inner = tokenizers::Tokenizer::from_file(path)
            .map_err(|e| Error::Checkpoint(format!("{}: cannot read the tokenizer: {e}", path.display())))?;
        Ok(Self { path: path.to_path_buf(), inner })
    }

    /// The id of token `token`, added tokens included.
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// Ids in use, added tokens included.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }
}

impl PromptTokenizer for HfTokenizer {
    fn kind(&self) -> &'static str {
        "tokenizer_json"
    }

    fn encode_prompt(&self, instruction: &str) -> Result<Vec<u32>> {
        let encoding = self
            .inner
            .encode(prompt_text(instruction), true)
            .map_err(|e| Error::Input(format!("{}: cannot tokenize {instruction:?}: {e}", self.path.display())))?;
        Ok(encoding.get_ids().to_vec())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_level_prompt() -> Result<()> {
        let t = ByteLevelTokenizer::new(&crate::OftConfig::tiny().prompt, 300)?;
        let ids = t.encode_prompt("  Pick up the Bowl ")?;
        let text = prompt_text("  Pick up the Bowl ");
        assert_eq!(text, "In: What action should the robot take to pick up the bowl?\nOut:");
        assert_eq!(ids.len(), 1 + text.len());
        assert_eq!(ids[0], 1);
        assert_eq!(ids[1], 4 + b'I' as u32, "ids above the special tokens (max id 3)");
        assert!(ByteLevelTokenizer::new(&crate::OftConfig::tiny().prompt, 100).is_err());
        Ok(())
    }
}
