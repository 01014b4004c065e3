//! Text tokenization with Hugging Face `tokenizers` and a `tokenizer.json` whose vocabulary
//! ends with the 256 action tokens, so that `vocab_size - 256 .. vocab_size` are exactly the
//! ids [`crate::action_tokenizer`] writes, as the last 256 ids of Llama's vocabulary are for
//! OpenVLA. The base policy and the verifier read the same file.

use std::path::Path;

use tokenizers::Tokenizer;

use crate::action_tokenizer::BINS;

/// Why a tokenizer could not be built, loaded or used.
#[derive(Debug, thiserror::Error)]
pub enum TextError {
    #[error("tokenizer {path}: {message}")]
    Load { path: String, message: String },
    #[error("building the tokenizer: {0}")]
    Build(String),
    #[error("tokenizer: {0}")]
    Encode(String),
    #[error("the tokenizer's last {BINS} ids must be action tokens; id {id} is {token:?}")]
    NoActionTokens { id: u32, token: Option<String> },
}

/// The name of action token `b` (bin index from the end: `vocab - 1 - b` is its id).
pub fn action_token_name(i: usize) -> String {
    format!("<act_{i}>")
}

/// A text tokenizer whose vocabulary ends with the action tokens.
#[derive(Clone)]
pub struct TextTokenizer {
    inner: Tokenizer,
    vocab_size: usize,
}

impl TextTokenizer {
    /// Loads a `tokenizer.json`. For checkpoints whose tokenizer carries no action tokens
    /// (Llama's, where OpenVLA reuses the last 256 ordinary ids), pass `require_action_tokens
    /// = false`.
    pub fn from_file(path: &Path, require_action_tokens: bool) -> Result<Self, TextError> {
        let inner = Tokenizer::from_file(path).map_err(|e| TextError::Load {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_tokenizer(inner, require_action_tokens)
    }

    /// Wraps a built tokenizer, checking that its last ids are the action tokens when
    /// `require_action_tokens`.
    pub fn from_tokenizer(
        inner: Tokenizer,
        require_action_tokens: bool,
    ) -> Result<Self, TextError> {
        let vocab_size = inner.get_vocab_size(true);
        if require_action_tokens {
            for i in 0..BINS {
                let id = (vocab_size - BINS + i) as u32;
                let token = inner.id_to_token(id);
                if token.as_deref() != Some(action_token_name(i).as_str()) {
                    return Err(TextError::NoActionTokens { id, token });
                }
            }
        }
        Ok(TextTokenizer { inner, vocab_size })
    }

    pub fn vocab_size(&self) -> usize {
        self.vocab_size
    }

    /// Token ids of `text`, without special tokens.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, TextError> {
        Ok(self
            .inner
            .encode(text, false)
            .map_err(|e| TextError::Encode(e.to_string()))?
            .get_ids()
            .to_vec())
    }

    /// The text of `ids`.
    pub fn decode(&self, ids: &[u32]) -> Result<String, TextError> {
        self.inner
            .decode(ids, true)
            .map_err(|e| TextError::Encode(e.to_string()))
    }

    /// The tokenizer as `tokenizer.json` text.
    pub fn to_json(&self) -> Result<String, TextError> {
        self.inner
            .to_string(true)
            .map_err(|e| TextError::Build(e.to_string()))
    }
}
