//! The parameters of the fast path as one flat `f32` buffer (weights, gradients and optimizer moments all
//! share this layout), with the official PyTorch key of every tensor. The order follows the computation:
//! the skeletal attention's q, k and v weights are adjacent, so they act as one `(3D, D)` matrix.

use crate::error::{Error, Result};
use crate::model::ModelConfig;
use std::collections::HashMap;

/// One named tensor in the flat buffer.
#[derive(Clone, Debug)]
pub struct Entry {
    pub name: String,
    pub shape: Vec<usize>,
    pub offset: usize,
    pub len: usize,
    /// Read as zeros when a checkpoint lacks every tensor of this group: tensors that start at zero and
    /// that an older run can turn on (the temporal relative biases, the self-conditioning embeddings).
    pub late_group: Option<&'static str>,
}

/// Offsets of one STT layer's tensors.
#[derive(Clone, Debug, Default)]
pub struct LayerParams {
    pub te_w: usize,
    pub te_b: usize,
    /// `[linear_q; linear_k; linear_v]` weights `(3D, D)` and biases `(3D)`.
    pub sqkv_w: usize,
    pub sqkv_b: usize,
    pub so_w: usize,
    pub so_b: usize,
    /// `in_proj_weight (3D, D)`, `in_proj_bias`.
    pub tin_w: usize,
    pub tin_b: usize,
    pub to_w: usize,
    pub to_b: usize,
    pub f1_w: usize,
    pub f1_b: usize,
    pub f2_w: usize,
    pub f2_b: usize,
    pub n1_g: usize,
    pub n1_b: usize,
    pub n2_g: usize,
    pub n2_b: usize,
    pub n3_g: usize,
    pub n3_b: usize,
    /// Temporal relative-offset biases `(H, 2 half + 2)`, when the model has them.
    pub trel: Option<usize>,
}

/// Offsets of every tensor.
/// Where named tensors come from: `name → (shape, values)`, `None` when the name is missing.
pub type NamedSource<'a> = dyn FnMut(&str) -> Option<(Vec<usize>, Vec<f32>)> + 'a;

#[derive(Clone, Debug, Default)]
pub struct Layout {
    pub entries: Vec<Entry>,
    pub len: usize,
    pub root_emb_w: usize,
    pub root_emb_b: usize,
    pub joint_emb_w: usize,
    pub joint_emb_b: usize,
    pub tpos_root_w: usize,
    pub tpos_root_b: usize,
    pub tpos_joint_w: usize,
    pub tpos_joint_b: usize,
    pub text_w: usize,
    pub text_b: usize,
    /// The self-conditioning embeddings of the previous x0 estimate `(D, 13)` (root, other joints; no
    /// bias: the motion embedding has one), when the model has them.
    pub self_root_w: Option<usize>,
    pub self_joint_w: Option<usize>,
    /// Distance embeddings `(d_max + 1, D)` for queries and keys, relation embeddings `(R, D)`.
    pub topo_q: usize,
    pub topo_k: usize,
    pub edge_q: usize,
    pub edge_k: usize,
    pub layers: Vec<LayerParams>,
    pub root_out_w: usize,
    pub root_out_b: usize,
    pub joint_out_w: usize,
    pub joint_out_b: usize,
}

impl Layout {
    pub fn new(c: &ModelConfig) -> Layout {
        let (d, f, ff, e) = (c.latent_dim, c.feature_len, c.ff_size, c.text_dim);
        let mut l = Layout::default();
        let add = |l: &mut Layout, name: String, shape: Vec<usize>| -> usize {
            let len = shape.iter().product();
            let offset = l.len;
            let late_group = crate::model::late_group(&name);
            l.entries.push(Entry { name, shape, offset, len, late_group });
            l.len += len;
            offset
        };
        let ip = "input_process";
        l.root_emb_w = add(&mut l, format!("{ip}.root_embedding.weight"), vec![d, f]);
        l.root_emb_b = add(&mut l, format!("{ip}.root_embedding.bias"), vec![d]);
        l.joint_emb_w = add(&mut l, format!("{ip}.joint_embedding.weight"), vec![d, f]);
        l.joint_emb_b = add(&mut l, format!("{ip}.joint_embedding.bias"), vec![d]);
        l.tpos_root_w = add(&mut l, format!("{ip}.tpos_root_embedding.weight"), vec![d, f]);
        l.tpos_root_b = add(&mut l, format!("{ip}.tpos_root_embedding.bias"), vec![d]);
        l.tpos_joint_w = add(&mut l, format!("{ip}.tpos_joint_embedding.weight"), vec![d, f]);
        l.tpos_joint_b = add(&mut l, format!("{ip}.tpos_joint_embedding.bias"), vec![d]);
        l.text_w = add(&mut l, format!("{ip}.text_embedding.weight"), vec![d, e]);
        l.text_b = add(&mut l, format!("{ip}.text_embedding.bias"), vec![d]);
        if c.self_condition {
            let sc = crate::model::SELF_COND;
            l.self_root_w = Some(add(&mut l, format!("{ip}.{sc}root_embedding.weight"), vec![d, f]));
            l.self_joint_w = Some(add(&mut l, format!("{ip}.{sc}joint_embedding.weight"), vec![d, f]));
        }
        let dec = "seqTransDecoder";
        l.topo_q = add(&mut l, format!("{dec}.topology_query_emb.weight"), vec![c.d_max + 1, d]);
        l.topo_k = add(&mut l, format!("{dec}.topology_key_emb.weight"), vec![c.d_max + 1, d]);
        l.edge_q = add(&mut l, format!("{dec}.edge_query_emb.weight"), vec![c.num_relations, d]);
        l.edge_k = add(&mut l, format!("{dec}.edge_key_emb.weight"), vec![c.num_relations, d]);
        for k in 0..c.num_layers {
            let p = format!("{dec}.layers.{k}");
            let mut lp = LayerParams { te_w: add(&mut l, format!("{p}.embed_timesteps.weight"), vec![d, d]), ..Default::default() };
            lp.te_b = add(&mut l, format!("{p}.embed_timesteps.bias"), vec![d]);
            lp.sqkv_w = add(&mut l, format!("{p}.spatial_attn.linear_q.weight"), vec![d, d]);
            add(&mut l, format!("{p}.spatial_attn.linear_k.weight"), vec![d, d]);
            add(&mut l, format!("{p}.spatial_attn.linear_v.weight"), vec![d, d]);
            lp.sqkv_b = add(&mut l, format!("{p}.spatial_attn.linear_q.bias"), vec![d]);
            add(&mut l, format!("{p}.spatial_attn.linear_k.bias"), vec![d]);
            add(&mut l, format!("{p}.spatial_attn.linear_v.bias"), vec![d]);
            lp.so_w = add(&mut l, format!("{p}.spatial_attn.output_layer.weight"), vec![d, d]);
            lp.so_b = add(&mut l, format!("{p}.spatial_attn.output_layer.bias"), vec![d]);
            lp.tin_w = add(&mut l, format!("{p}.temporal_attn.in_proj_weight"), vec![3 * d, d]);
            lp.tin_b = add(&mut l, format!("{p}.temporal_attn.in_proj_bias"), vec![3 * d]);
            lp.to_w = add(&mut l, format!("{p}.temporal_attn.out_proj.weight"), vec![d, d]);
            lp.to_b = add(&mut l, format!("{p}.temporal_attn.out_proj.bias"), vec![d]);
            lp.f1_w = add(&mut l, format!("{p}.linear1.weight"), vec![ff, d]);
            lp.f1_b = add(&mut l, format!("{p}.linear1.bias"), vec![ff]);
            lp.f2_w = add(&mut l, format!("{p}.linear2.weight"), vec![d, ff]);
            lp.f2_b = add(&mut l, format!("{p}.linear2.bias"), vec![d]);
            lp.n1_g = add(&mut l, format!("{p}.norm1.weight"), vec![d]);
            lp.n1_b = add(&mut l, format!("{p}.norm1.bias"), vec![d]);
            lp.n2_g = add(&mut l, format!("{p}.norm2.weight"), vec![d]);
            lp.n2_b = add(&mut l, format!("{p}.norm2.bias"), vec![d]);
            lp.n3_g = add(&mut l, format!("{p}.norm3.weight"), vec![d]);
            lp.n3_b = add(&mut l, format!("{p}.norm3.bias"), vec![d]);
            if c.temporal_relative_bias {
                lp.trel = Some(add(&mut l, format!("{p}.temporal_attn.{}", crate::model::RELATIVE_BIAS), vec![c.num_heads, c.temporal_band()]));
            }
            l.layers.push(lp);
        }
        let op = "output_process";
        l.root_out_w = add(&mut l, format!("{op}.root_dembedding.weight"), vec![f, d]);
        l.root_out_b = add(&mut l, format!("{op}.root_dembedding.bias"), vec![f]);
        l.joint_out_w = add(&mut l, format!("{op}.joint_dembedding.weight"), vec![f, d]);
        l.joint_out_b = add(&mut l, format!("{op}.joint_dembedding.bias"), vec![f]);
        l
    }

    /// Fill a flat buffer from named tensors (extra names are ignored, e.g. the reference's unused
    /// `self_attn` modules); every entry must be present with its shape, except those read as zeros when
    /// missing (all of their group missing: a checkpoint older than the tensors).
    pub fn gather(&self, get: &mut NamedSource<'_>, what: &str) -> Result<Vec<f32>> {
        let mut out = vec![0f32; self.len];
        // an older checkpoint lacks all of a group; one that has some and lacks others is damaged
        let mut present = std::collections::HashSet::new();
        for e in &self.entries {
            if let Some(g) = e.late_group.filter(|_| get(&e.name).is_some()) {
                present.insert(g);
            }
        }
        for e in &self.entries {
            let Some((shape, data)) = get(&e.name) else {
                if e.late_group.is_some_and(|g| !present.contains(g)) {
                    continue;
                }
                return Err(Error::invalid(format!("{what}: missing tensor {}", e.name)));
            };
            if shape != e.shape || data.len() != e.len {
                return Err(Error::invalid(format!("{what}: tensor {} has shape {shape:?}, the model needs {:?}", e.name, e.shape)));
            }
            out[e.offset..e.offset + e.len].copy_from_slice(&data);
        }
        Ok(out)
    }

    /// Named views of a flat buffer.
    pub fn split<'a>(&'a self, flat: &'a [f32]) -> impl Iterator<Item = (&'a Entry, &'a [f32])> + 'a {
        self.entries.iter().map(move |e| (e, &flat[e.offset..e.offset + e.len]))
    }

    /// Index of entries by name.
    pub fn by_name(&self) -> HashMap<&str, &Entry> {
        self.entries.iter().map(|e| (e.name.as_str(), e)).collect()
    }
}
