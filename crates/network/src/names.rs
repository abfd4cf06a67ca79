//! The exact tensor list of a weights file, derived from its config (MODEL.md §6).

use crate::config::Config;
use crate::{HEAD_OUT_CHANNELS, HEAD_SHUFFLE, MATCHER_CHANNELS};

/// A DA2 checkpoint names the encoder `pretrained.`; the file format names it `encoder.`.
pub const DA2_ENCODER_PREFIX: &str = "pretrained.";
pub const ENCODER_PREFIX: &str = "encoder.";

/// The name a file tensor is validated under: `pretrained.X` becomes `encoder.X`.
pub fn canonical_name(name: &str) -> String {
    match name.strip_prefix(DA2_ENCODER_PREFIX) {
        Some(rest) => format!("{ENCODER_PREFIX}{rest}"),
        None => name.to_string(),
    }
}

// MODEL.md ambiguity: §6 lists `mask_token`, the `num_batches_tracked` counters and
// refinenet4's `resConfUnit1` among the names, but the network never reads them. They
// are optional here: accepted (without any shape or dtype check) when present, never
// required, and not written by `init_weights`.
/// Tensors a file may carry that the network does not use (checked after
/// [`canonical_name`]): the DINOv2 mask token, torchvision's BatchNorm counters and the
/// `resConfUnit1` of `refinenet4`, which has no skip input (MODEL.md §5.5).
pub fn is_ignored(canonical: &str) -> bool {
    canonical == "encoder.mask_token"
        || (canonical.starts_with("matcher.") && canonical.ends_with(".num_batches_tracked"))
        || canonical.starts_with("head.scratch.refinenet4.resConfUnit1.")
}

struct List(Vec<(String, Vec<usize>)>);

impl List {
    fn add(&mut self, name: String, shape: &[usize]) {
        self.0.push((name, shape.to_vec()));
    }
    fn linear(&mut self, p: &str, inp: usize, out: usize) {
        self.add(format!("{p}.weight"), &[out, inp]);
        self.add(format!("{p}.bias"), &[out]);
    }
    fn norm(&mut self, p: &str, dim: usize) {
        self.add(format!("{p}.weight"), &[dim]);
        self.add(format!("{p}.bias"), &[dim]);
    }
    fn conv(&mut self, p: &str, inp: usize, out: usize, k: usize, bias: bool) {
        self.add(format!("{p}.weight"), &[out, inp, k, k]);
        if bias {
            self.add(format!("{p}.bias"), &[out]);
        }
    }
    fn batch_norm(&mut self, p: &str, ch: usize) {
        for s in ["weight", "bias", "running_mean", "running_var"] {
            self.add(format!("{p}.{s}"), &[ch]);
        }
    }
    fn block(&mut self, p: &str, c: &Config, qk_norm: bool) {
        let (d, m) = (c.dim, c.mlp_hidden());
        self.norm(&format!("{p}.norm1"), d);
        self.linear(&format!("{p}.attn.qkv"), d, 3 * d);
        if qk_norm {
            self.norm(&format!("{p}.attn.q_norm"), c.head_dim());
            self.norm(&format!("{p}.attn.k_norm"), c.head_dim());
        }
        self.linear(&format!("{p}.attn.proj"), d, d);
        self.add(format!("{p}.ls1.gamma"), &[d]);
        self.norm(&format!("{p}.norm2"), d);
        self.linear(&format!("{p}.mlp.fc1"), d, m);
        self.linear(&format!("{p}.mlp.fc2"), m, d);
        self.add(format!("{p}.ls2.gamma"), &[d]);
    }
}

/// Every tensor the network needs, with its PyTorch shape, in a fixed order (module
/// order: encoder, matcher, ray and cost embeddings, trunk, head). Ignored extras
/// ([`is_ignored`]) are not listed.
pub fn expected_tensors(c: &Config) -> Vec<(String, Vec<usize>)> {
    let mut l = List(Vec::new());
    let d = c.dim;
    let p = c.patch;
    // Encoder (DINOv2 / DA2 names).
    l.add("encoder.cls_token".into(), &[1, 1, d]);
    l.add("encoder.pos_embed".into(), &[1, 1 + c.pos_grid * c.pos_grid, d]);
    l.conv("encoder.patch_embed.proj", 3, d, p, true);
    for i in 0..c.encoder_depth {
        l.block(&format!("encoder.blocks.{i}"), c, false);
    }
    l.norm("encoder.norm", d);
    // Matcher (torchvision resnet18 stem + layer1).
    let m = MATCHER_CHANNELS;
    l.conv("matcher.conv1", 3, m, 7, false);
    l.batch_norm("matcher.bn1", m);
    for b in 0..2 {
        for k in 1..=2 {
            l.conv(&format!("matcher.layer1.{b}.conv{k}"), m, m, 3, false);
            l.batch_norm(&format!("matcher.layer1.{b}.bn{k}"), m);
        }
    }
    // Ray and cost tokens.
    l.conv("ray_embed.proj", 6, d, p, true);
    l.linear("ray_merge.fc1", 2 * d, d);
    l.linear("ray_merge.fc2", d, d);
    l.conv("cost_embed.proj", c.hypotheses, d, 2, true);
    l.linear("cost_merge.fc1", 2 * d, d);
    l.linear("cost_merge.fc2", d, d);
    // Trunk.
    l.block("trunk.frame", c, true);
    l.block("trunk.global", c, true);
    // Head.
    let (oc, f) = (c.head_channels, c.head_features);
    l.norm("head.norm", 2 * d);
    for (i, o) in oc.iter().enumerate() {
        l.conv(&format!("head.projects.{i}"), 2 * d, *o, 1, true);
    }
    // ConvTranspose weights are [in, out, kh, kw]; here in == out.
    l.add("head.resize_layers.0.weight".into(), &[oc[0], oc[0], 4, 4]);
    l.add("head.resize_layers.0.bias".into(), &[oc[0]]);
    l.add("head.resize_layers.1.weight".into(), &[oc[1], oc[1], 2, 2]);
    l.add("head.resize_layers.1.bias".into(), &[oc[1]]);
    l.conv("head.resize_layers.3", oc[3], oc[3], 3, true);
    for (i, o) in oc.iter().enumerate() {
        l.conv(&format!("head.scratch.layer{}_rn", i + 1), *o, f, 3, false);
    }
    for r in 1..=4 {
        let units: &[usize] = if r == 4 { &[2] } else { &[1, 2] };
        for u in units {
            for k in 1..=2 {
                l.conv(&format!("head.scratch.refinenet{r}.resConfUnit{u}.conv{k}"), f, f, 3, true);
            }
        }
        l.conv(&format!("head.scratch.refinenet{r}.out_conv"), f, f, 1, true);
    }
    // MODEL.md ambiguity: §5.5 says "`proj` 1x1 128→80" (the paper: "a single MLP"); it
    // is read as a 1x1 Conv2d with bias, weight [80, F, 1, 1]. Likewise every conv and
    // linear layer has a bias (PyTorch's default; DINOv2 and VGGT use qkv_bias=True)
    // except where the spec says "no bias": `layer{1..4}_rn` and the matcher's convs.
    l.conv("head.proj", f, HEAD_OUT_CHANNELS * HEAD_SHUFFLE * HEAD_SHUFFLE, 1, true);
    l.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn the_list_has_no_duplicates_and_the_base_model_has_the_expected_size() {
        let list = expected_tensors(&Config::base());
        let names: HashSet<_> = list.iter().map(|(n, _)| n.clone()).collect();
        assert_eq!(names.len(), list.len());
        let params: usize = list.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
        // ViT-B/14 (~86.6M) + ResNet18 stem/layer1 (~0.16M) + trunk (2 blocks, ~14.2M)
        // + embeddings/merges + DPT head: well over 100M, well under 130M.
        assert!((100_000_000..130_000_000).contains(&params), "{params}");
        assert!(names.contains("encoder.blocks.11.mlp.fc2.weight"));
        assert!(names.contains("head.scratch.refinenet4.resConfUnit2.conv1.weight"));
        assert!(!names.contains("head.scratch.refinenet4.resConfUnit1.conv1.weight"));
        assert!(!names.contains("head.resize_layers.2.weight"));
    }

    #[test]
    fn prefixes_and_ignored_names() {
        assert_eq!(canonical_name("pretrained.blocks.0.ls1.gamma"), "encoder.blocks.0.ls1.gamma");
        assert_eq!(canonical_name("head.norm.weight"), "head.norm.weight");
        assert!(is_ignored(&canonical_name("pretrained.mask_token")));
        assert!(is_ignored("matcher.layer1.0.bn2.num_batches_tracked"));
        assert!(is_ignored("head.scratch.refinenet4.resConfUnit1.conv2.bias"));
        assert!(!is_ignored("head.scratch.refinenet3.resConfUnit1.conv2.bias"));
    }
}
