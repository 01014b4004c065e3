//! The tiny configuration's own tokenizer: a byte-level BPE that this project trains on the
//! prompt template and the task vocabulary, with the 256 action tokens as the last ids (see
//! [`verispace_nn::text`], where the tokenizer type itself lives).

use tokenizers::models::bpe::{BpeTrainerBuilder, BPE};
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::{AddedToken, NormalizerWrapper, Tokenizer, TokenizerBuilder, TokenizerImpl};
use verispace_nn::action_tokenizer::BINS;
pub use verispace_nn::text::{action_token_name, TextError, TextTokenizer};

use super::prompt::{self, Layout, Reasoning, Segment};

/// BPE vocabulary of the shipped tiny tokenizer (`models/tiny/tokenizer.json`).
pub const TINY_BPE_VOCAB: usize = 1024;

/// Words the reasoning annotations and instructions use beyond the prompt template.
const VOCABULARY: &str = "put carrot on plate. put eggplant into yellow basket. stack the green block on the yellow block. \
put the spoon on the towel. The carrot, the plate, the eggplant, the yellow basket, the green block, the yellow block, \
the spoon, the towel and the gripper are visible at x y z left of right of in front of behind above below on top of \
inside next to near far from touching holding open closed moves up down forward backward rotates by m cm mm degrees \
0 1 2 3 4 5 6 7 8 9 10 0.0 0.1 0.2 0.5 -0.1 -0.2 is not yes no distance height the target the source object goal state \
current state after the action before the action closer farther collision risk high low good bad progress toward away.";

/// The corpus the tiny tokenizer is trained on: every prompt layout and mode for the four
/// tasks, plus [`VOCABULARY`].
pub fn tiny_corpus() -> Vec<String> {
    let tasks = [
        "put carrot on plate",
        "put eggplant into yellow basket",
        "stack the green block on the yellow block",
        "put the spoon on the towel",
    ];
    let mut out = vec![VOCABULARY.to_string()];
    for task in tasks {
        for reasoning in [Reasoning::Off, Reasoning::Prompted, Reasoning::Generate] {
            for layout in [Layout::Paper, Layout::SharedReasoning] {
                let p = prompt::build(task, reasoning, layout);
                for s in p.prefix.iter().chain(&p.candidate) {
                    if let Segment::Text(t) = s {
                        out.push(t.clone());
                    }
                }
            }
        }
    }
    out
}

/// Trains the tiny configuration's tokenizer: byte-level BPE with `bpe_vocab` entries on
/// [`tiny_corpus`] (byte-level, so any text encodes), then the 256 action tokens.
/// Deterministic: the same call gives the same `tokenizer.json`.
pub fn build_tiny_tokenizer(bpe_vocab: usize) -> Result<TextTokenizer, TextError> {
    let build = |e: tokenizers::Error| TextError::Build(e.to_string());
    let mut trainer = BpeTrainerBuilder::new()
        .show_progress(false)
        .vocab_size(bpe_vocab)
        .min_frequency(1)
        .initial_alphabet(ByteLevel::alphabet().into_iter().collect())
        .special_tokens(vec![AddedToken::from("<unk>", true)])
        .build();
    let mut bpe: TokenizerImpl<BPE, NormalizerWrapper, ByteLevel, ByteLevel, ByteLevel> =
        TokenizerBuilder::new()
            .with_model(BPE::default())
            .with_normalizer(None)
            // No prefix space: the prompt is tokenized segment by segment and must join exactly.
            .with_pre_tokenizer(Some(ByteLevel::default().add_prefix_space(false)))
            .with_post_processor(Some(ByteLevel::default()))
            .with_decoder(Some(ByteLevel::default()))
            .build()
            .map_err(build)?;
    bpe.train(&mut trainer, tiny_corpus().into_iter())
        .map_err(build)?;
    let json = bpe.to_string(false).map_err(build)?;
    let mut tokenizer: Tokenizer = json.parse().map_err(build)?;
    let actions: Vec<AddedToken> = (0..BINS)
        .map(|i| AddedToken::from(action_token_name(i), true))
        .collect();
    tokenizer.add_special_tokens(actions).map_err(build)?;
    TextTokenizer::from_tokenizer(tokenizer, true)
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    #[test]
    fn the_tiny_tokenizer_round_trips_text_and_ends_with_action_tokens() {
        let tok = build_tiny_tokenizer(600).unwrap();
        let v = tok.vocab_size();
        assert!(v > BINS && v <= 600 + BINS, "{v}");
        let text =
            "The robot manipulation arm is attempting to put carrot on plate. Distance 0.12 m!";
        let ids = tok.encode(text).unwrap();
        assert!(
            ids.iter().all(|&i| (i as usize) < v - BINS),
            "text never maps to action ids"
        );
        assert_eq!(tok.decode(&ids).unwrap(), text);
        // Template words are single tokens or close to it.
        assert!(tok.encode(" robot").unwrap().len() == 1);
        // Deterministic.
        assert_eq!(
            build_tiny_tokenizer(600).unwrap().to_json().unwrap(),
            tok.to_json().unwrap()
        );
    }

    #[test]
    fn the_shipped_tiny_tokenizer_is_what_the_build_command_makes() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny/tokenizer.json");
        let shipped =
            std::fs::read_to_string(&path).expect("models/tiny/tokenizer.json is shipped");
        let built = build_tiny_tokenizer(TINY_BPE_VOCAB)
            .unwrap()
            .to_json()
            .unwrap();
        assert_eq!(
            shipped.trim_end(),
            built,
            "rebuild with `verispace build-tokenizer`"
        );
        TextTokenizer::from_file(&path, true).unwrap();
    }

    #[test]
    fn a_tokenizer_without_action_tokens_is_refused_when_they_are_required() {
        let dir = std::env::temp_dir().join(format!("verispace-tok-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let tok = build_tiny_tokenizer(400).unwrap();
        let good = dir.join("good.json");
        std::fs::write(&good, tok.to_json().unwrap()).unwrap();
        let back = TextTokenizer::from_file(&good, true).unwrap();
        assert_eq!(back.vocab_size(), tok.vocab_size());

        let mut bare: Tokenizer = tok.to_json().unwrap().parse().unwrap();
        bare.add_special_tokens([AddedToken::from("<extra>", true)])
            .unwrap();
        let bad = dir.join("bad.json");
        bare.save(&bad, false).unwrap();
        let err = TextTokenizer::from_file(&bad, true).err().expect("refused");
        assert!(matches!(err, TextError::NoActionTokens { .. }), "{err}");
        assert!(TextTokenizer::from_file(&bad, false).is_ok());
        assert!(matches!(
            TextTokenizer::from_file(&dir.join("none.json"), true),
            Err(TextError::Load { .. })
        ));
    }
}
