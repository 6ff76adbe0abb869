//! The registered backbones, as the command sees them: by name, by the checkpoints they read, and by the
//! options they contribute to the command line. The list itself is the caller's (the `maq` binary's
//! main.rs, or an out-of-tree crate's): nothing here names a backbone.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use maq::{Backbone, BackboneOption, BackboneOptions, LoadRequest, Policy, Runtime};

/// `config.json`, where a policy directory keeps its `type`.
const CONFIG_FILE: &str = "config.json";

pub struct Registry<'a> {
    backbones: &'a [&'a dyn Backbone],
}

impl<'a> Registry<'a> {
    /// Checks that names are unique and that options with the same name mean the same thing.
    pub fn new(backbones: &'a [&'a dyn Backbone]) -> anyhow::Result<Self> {
        if backbones.is_empty() {
            bail!("the command needs at least one registered backbone");
        }
        for (i, b) in backbones.iter().enumerate() {
            if backbones[..i].iter().any(|o| o.name() == b.name()) {
                bail!("two registered backbones are named '{}'", b.name());
            }
            if b.presets().is_empty() {
                bail!("backbone '{}' has no preset", b.name());
            }
            for option in b.options() {
                let clash = backbones[..i].iter().flat_map(|o| o.options()).find(|o| o.name == option.name && o.kind != option.kind);
                if clash.is_some() {
                    bail!("backbones declare --{} with different kinds of value", option.name);
                }
            }
        }
        Ok(Self { backbones })
    }

    pub fn names(&self) -> Vec<&'static str> {
        self.backbones.iter().map(|b| b.name()).collect()
    }

    /// The first registered backbone: the default of `maq train` and `maq demo`.
    pub fn first(&self) -> &'a dyn Backbone {
        self.backbones[0]
    }

    /// The backbones in registry order.
    pub fn iter(&self) -> impl Iterator<Item = &'a dyn Backbone> + '_ {
        self.backbones.iter().copied()
    }

    pub fn get(&self, name: &str) -> anyhow::Result<&'a dyn Backbone> {
        self.backbones
            .iter()
            .copied()
            .find(|b| b.name() == name)
            .with_context(|| format!("unknown backbone '{name}' (registered: {})", self.names().join(", ")))
    }

    /// Every backbone option once, with the backbones that declare it.
    pub fn options(&self) -> Vec<(BackboneOption, Vec<&'static str>)> {
        let mut out: Vec<(BackboneOption, Vec<&'static str>)> = Vec::new();
        for b in self.backbones {
            for option in b.options() {
                match out.iter_mut().find(|(o, _)| o.name == option.name) {
                    Some((_, owners)) => owners.push(b.name()),
                    None => out.push((*option, vec![b.name()])),
                }
            }
        }
        out
    }

    /// Refuses options `backbone` does not declare (an option of another backbone would be ignored).
    pub fn check_options(&self, backbone: &dyn Backbone, options: &BackboneOptions) -> anyhow::Result<()> {
        for name in options.names() {
            if !backbone.options().iter().any(|o| o.name == name) {
                let owners: Vec<&str> =
                    self.backbones.iter().filter(|b| b.options().iter().any(|o| o.name == name)).map(|b| b.name()).collect();
                bail!("--{name} is an option of {}, not of {}", owners.join(", "), backbone.name());
            }
        }
        Ok(())
    }

    /// The backbone that reads the checkpoint at `path` and the policy directory itself: `path`, or for a
    /// training run's output directory its newest checkpoint. A `config.json` whose `type` names a
    /// backbone decides; otherwise the one backbone that recognizes the layout.
    pub fn backbone_of(&self, path: &Path) -> anyhow::Result<(&'a dyn Backbone, PathBuf)> {
        if !path.exists() {
            bail!("{}: no such file or directory", path.display());
        }
        let dir = policy_dir(path)?;
        if let Some(kind) = policy_type(&dir)? {
            return Ok((self.get(&kind).with_context(|| format!("{}: policy type '{kind}'", dir.join(CONFIG_FILE).display()))?, dir));
        }
        let readers: Vec<&dyn Backbone> = self.backbones.iter().copied().filter(|b| b.recognizes(&dir)).collect();
        match readers.as_slice() {
            [b] => Ok((*b, dir)),
            // `policy_dir` found no checkpoint in it: a run stopped (or still running) before its first.
            [] if maq::trainer::holds_run(&dir) => bail!(
                "{}: a `maq train` run that has saved no checkpoint yet (the first comes after --checkpoint-every steps, and at its last step)",
                dir.display()
            ),
            [] => bail!(
                "{}: not a checkpoint any registered backbone reads (no config.json with a \"type\" of {}, and no layout of theirs)",
                dir.display(),
                self.names().join(", ")
            ),
            several => bail!(
                "{}: more than one backbone reads this layout ({})",
                dir.display(),
                several.iter().map(|b| b.name()).collect::<Vec<_>>().join(", ")
            ),
        }
    }

    /// The backbone whose checkpoint `path` is, when one reads it (`None` if none or several do: then the
    /// backbone asked for says what is wrong when it reads the files).
    pub fn checkpoint_backbone(&self, path: &Path) -> Option<&'a dyn Backbone> {
        self.backbone_of(path).ok().map(|(b, _)| b)
    }

    /// Refuses a checkpoint given as `flag` that another backbone reads: `backbone`'s reader would fail
    /// on it with an error about its own files (a missing tensor, a directory read as a file).
    pub fn check_checkpoint_of(&self, backbone: &dyn Backbone, path: &Path, flag: &str) -> anyhow::Result<()> {
        match self.checkpoint_backbone(path) {
            Some(owner) if owner.name() != backbone.name() => bail!(
                "{flag} {}: a checkpoint of {}, not of {}: pass --backbone {} (or leave --backbone out)",
                path.display(),
                owner.name(),
                backbone.name(),
                owner.name()
            ),
            _ => Ok(()),
        }
    }

    /// Loads the policy at `path` (a directory, a training run, or with `--features hf-hub` a Hub
    /// repository id) on `runtime`; returns it with its directory.
    pub fn load(&self, path: &Path, runtime: &Runtime, options: &BackboneOptions) -> anyhow::Result<(Box<dyn Policy>, PathBuf)> {
        let downloaded;
        let path = if path.exists() {
            path
        } else {
            downloaded = self.download(path)?;
            downloaded.as_path()
        };
        let (backbone, dir) = self.backbone_of(path)?;
        self.check_options(backbone, options)?;
        backbone.check_runtime(runtime)?;
        let policy = backbone
            .load(&dir, &LoadRequest { runtime, options })
            .with_context(|| format!("loading the {} checkpoint {}", backbone.name(), dir.display()))?;
        Ok((policy, dir))
    }

    /// A path that does not exist, taken as a Hub repository id (`org/name`): the files every registered
    /// backbone's checkpoints consist of are downloaded into the Hugging Face cache.
    fn download(&self, path: &Path) -> anyhow::Result<PathBuf> {
        let id = path.to_string_lossy();
        #[cfg(feature = "hf-hub")]
        {
            let (owner, name) = id
                .split_once('/')
                .filter(|(o, n)| !o.is_empty() && !n.is_empty() && !n.contains('/'))
                .with_context(|| format!("'{id}' is neither a local path nor a Hub repository id (org/name)"))?;
            let patterns: Vec<String> = self.backbones.iter().flat_map(|b| b.hub_files()).map(|p| p.to_string()).collect();
            eprintln!("{id}: not a local path, downloading it from the Hugging Face Hub into its cache");
            let client = hf_hub::HFClientSync::new().with_context(|| format!("downloading {id}"))?;
            client.model(owner, name).snapshot_download().allow_patterns(patterns).send().with_context(|| format!("downloading {id}"))
        }
        #[cfg(not(feature = "hf-hub"))]
        bail!("{id}: no such file or directory (Hub repository ids download only in a build with `--features hf-hub`)")
    }
}

/// The `type` in a policy directory's `config.json`, if it has one.
fn policy_type(dir: &Path) -> anyhow::Result<Option<String>> {
    let file = dir.join(CONFIG_FILE);
    if !file.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&file).with_context(|| format!("{}: cannot read the policy config", file.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}: invalid JSON", file.display()))?;
    Ok(value.get("type").and_then(|t| t.as_str()).map(str::to_string))
}

/// The policy directory `path` names: itself, or for a training run's output directory its newest checkpoint.
pub fn policy_dir(path: &Path) -> anyhow::Result<PathBuf> {
    Ok(match maq::trainer::latest_checkpoint(path)? {
        Some((_, dir)) if !path.join(CONFIG_FILE).is_file() => dir,
        _ => path.to_path_buf(),
    })
}
