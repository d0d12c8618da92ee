//! T5 encoder (e.g. t5-base, as the reference uses) from a local folder with `model.safetensors`,
//! `config.json` and `tokenizer.json`, through candle-transformers. Embedding = mean of the last hidden
//! state over all tokens including the EOS token (the reference's masked mean; names are encoded one by one,
//! so no padding is involved). Not normalised, as in the reference.

use crate::error::{Error, Result};
use candle_core::{DType, Device, Tensor};
use candle_transformers::models::t5::{Config, T5EncoderModel};
use std::path::Path;

/// `d_model` of the checkpoint in `dir`.
pub fn dim(dir: &Path) -> Result<usize> {
    Ok(config(dir)?.d_model)
}

fn config(dir: &Path) -> Result<Config> {
    let p = dir.join("config.json");
    let text = std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?;
    serde_json::from_str(&text).map_err(|e| Error::codec(&p, "invalid T5 config", e))
}

pub fn encode(dir: &Path, texts: &[String]) -> Result<Vec<Vec<f32>>> {
    let cfg = config(dir)?;
    let tok_path = dir.join("tokenizer.json");
    let tokenizer = super::load_tokenizer(&tok_path)?;
    let weights = dir.join("model.safetensors");
    if !weights.exists() {
        return Err(Error::file(&weights, "missing: a T5 folder needs model.safetensors, config.json and tokenizer.json"));
    }
    let dev = Device::Cpu;
    let vb = unsafe { candle_nn::VarBuilder::from_mmaped_safetensors(std::slice::from_ref(&weights), DType::F32, &dev) }
        .map_err(|e| Error::codec(&weights, "cannot read weights", e))?;
    let mut model = T5EncoderModel::load(vb, &cfg).map_err(|e| Error::codec(&weights, "not a T5 encoder checkpoint", e))?;
    let ce = |e: candle_core::Error| Error::compute("T5", e);
    let mut out = Vec::with_capacity(texts.len());
    for t in texts {
        if t.trim().is_empty() {
            out.push(vec![0f32; cfg.d_model]);
            continue;
        }
        let enc = tokenizer.encode(t.as_str(), true).map_err(|e| Error::invalid(format!("T5 tokenizer: {e}")))?;
        let mut ids = enc.get_ids().to_vec();
        if ids.last() != Some(&(cfg.eos_token_id as u32)) {
            ids.push(cfg.eos_token_id as u32);
        }
        let ids = Tensor::new(ids.as_slice(), &dev).and_then(|x| x.unsqueeze(0)).map_err(ce)?;
        let h = model.forward(&ids).map_err(ce)?; // (1, n, d_model)
        let v: Vec<f32> = h.mean(1).and_then(|m| m.flatten_all()).and_then(|m| m.to_vec1()).map_err(ce)?;
        out.push(v);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::{VarBuilder, VarMap};

    /// A tiny random T5 encoder with a word-level tokenizer, written and read back through the real code path.
    #[test]
    fn loads_a_local_t5_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let cfg_json = r#"{"vocab_size": 64, "d_model": 16, "d_kv": 4, "d_ff": 32, "num_layers": 2, "num_heads": 4,
            "relative_attention_num_buckets": 8, "relative_attention_max_distance": 16, "dropout_rate": 0.0,
            "layer_norm_epsilon": 1e-6, "initializer_factor": 1.0, "feed_forward_proj": "relu",
            "is_encoder_decoder": true, "pad_token_id": 0, "eos_token_id": 1}"#;
        std::fs::write(dir.path().join("config.json"), cfg_json).unwrap();
        let cfg: Config = serde_json::from_str(cfg_json).unwrap();
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        T5EncoderModel::load(vb, &cfg).unwrap();
        for v in vm.all_vars() {
            v.set(&(Tensor::randn(0f32, 0.5, v.shape(), &Device::Cpu).unwrap())).unwrap();
        }
        vm.save(dir.path().join("model.safetensors")).unwrap();
        let words = ["<pad>", "</s>", "<unk>", "left", "right", "thigh", "head", "tail"];
        let vocab: std::collections::HashMap<String, u32> = words.iter().enumerate().map(|(i, w)| (w.to_string(), i as u32)).collect();
        let model = tokenizers::models::wordlevel::WordLevel::builder().vocab(vocab.into_iter().collect()).unk_token("<unk>".into()).build().unwrap();
        let mut tok = tokenizers::Tokenizer::new(model);
        tok.with_pre_tokenizer(Some(tokenizers::pre_tokenizers::whitespace::Whitespace {}));
        let _ = tok.with_normalizer(Some(tokenizers::normalizers::utils::Lowercase));
        tok.save(dir.path().join("tokenizer.json"), false).unwrap();
        assert_eq!(dim(dir.path()).unwrap(), 16);
        let v = encode(dir.path(), &["Left Thigh".into(), "Right Thigh".into(), "".into()]).unwrap();
        assert_eq!(v.len(), 3);
        assert_eq!(v[0].len(), 16);
        assert!(v[0].iter().all(|x| x.is_finite()));
        assert_ne!(v[0], v[1]);
        assert!(v[2].iter().all(|&x| x == 0.0));
        let e = encode(Path::new("/nonexistent"), &["x".into()]).unwrap_err().to_string();
        assert!(e.contains("config.json"), "{e}");
    }
}
