//! Resolving a hub id to a local snapshot directory through `hf-hub`, as the Python hub client does.
//!
//! Cache location: `HF_HUB_CACHE`, else `HF_HOME/hub`, else `~/.cache/huggingface/hub`.
//! With `HF_HUB_OFFLINE=1` only the cache is read and a missing file is an error that says so;
//! otherwise files missing from the cache are downloaded with a progress bar.

use std::path::{Path, PathBuf};

use hf_hub::api::sync::ApiBuilder;
use hf_hub::{Cache, Repo, RepoType};

use crate::error::{ModelError, Result};

/// Where the hub cache lives and whether the network may be used.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HubSettings {
    pub cache_dir: PathBuf,
    pub offline: bool,
    pub token: Option<String>,
}

impl HubSettings {
    /// As huggingface_hub reads the environment: `HF_HUB_CACHE`, else `HF_HOME/hub`, else
    /// `~/.cache/huggingface/hub`; `HF_HUB_OFFLINE` = 1/true/yes/on; `HF_TOKEN`, else the cached token.
    pub fn from_env() -> Self {
        let cache_dir = if let Some(dir) = non_empty_env("HF_HUB_CACHE") {
            PathBuf::from(dir)
        } else if let Some(home) = non_empty_env("HF_HOME") {
            PathBuf::from(home).join("hub")
        } else {
            let home = non_empty_env("HOME").unwrap_or_else(|| ".".into());
            PathBuf::from(home)
                .join(".cache")
                .join("huggingface")
                .join("hub")
        };
        let offline = non_empty_env("HF_HUB_OFFLINE")
            .map(|v| matches!(v.to_ascii_lowercase().as_str(), "1" | "true" | "yes" | "on"))
            .unwrap_or(false);
        let token = non_empty_env("HF_TOKEN").or_else(|| Cache::new(cache_dir.clone()).token());
        Self {
            cache_dir,
            offline,
            token,
        }
    }
}

fn non_empty_env(name: &str) -> Option<String> {
    std::env::var(name).ok().filter(|v| !v.is_empty())
}

enum Fetcher {
    Cache(hf_hub::CacheRepo),
    Api(hf_hub::api::sync::ApiRepo),
}

/// Makes every file of a NaVILA checkpoint present locally and returns the snapshot directory.
pub fn resolve(repo: &str, revision: &str, settings: &HubSettings) -> Result<PathBuf> {
    let hub_repo = Repo::with_revision(repo.to_string(), RepoType::Model, revision.to_string());
    let fetcher = if settings.offline {
        Fetcher::Cache(Cache::new(settings.cache_dir.clone()).repo(hub_repo))
    } else {
        let api = ApiBuilder::new()
            .with_cache_dir(settings.cache_dir.clone())
            .with_token(settings.token.clone())
            .with_progress(true)
            .build()
            .map_err(|e| hub_error(repo, "-", e.to_string()))?;
        Fetcher::Api(api.repo(hub_repo))
    };
    let fetch = |file: &str| -> Result<PathBuf> {
        match &fetcher {
            Fetcher::Cache(cache) => cache.get(file).ok_or_else(|| {
                hub_error(
                    repo,
                    file,
                    "not in the local cache and HF_HUB_OFFLINE is set".into(),
                )
            }),
            Fetcher::Api(api) => api
                .get(file)
                .map_err(|e| hub_error(repo, file, e.to_string())),
        }
    };
    let try_fetch = |file: &str| fetch(file).ok();

    let top = fetch("config.json")?;
    let root = top
        .parent()
        .map(Path::to_path_buf)
        .ok_or_else(|| hub_error(repo, "config.json", "cached file has no parent".into()))?;
    for file in [
        "llm/config.json",
        "llm/tokenizer.json",
        "vision_tower/config.json",
        "vision_tower/model.safetensors",
        "mm_projector/config.json",
        "mm_projector/model.safetensors",
    ] {
        fetch(file)?;
    }
    for optional in [
        "llm/generation_config.json",
        "llm/tokenizer_config.json",
        "llm/special_tokens_map.json",
    ] {
        try_fetch(optional);
    }
    match try_fetch("llm/model.safetensors.index.json") {
        Some(index) => {
            for shard in crate::checkpoint::shard_names(&index)? {
                fetch(&format!("llm/{shard}"))?;
            }
        }
        None => {
            fetch("llm/model.safetensors")?;
        }
    }
    Ok(root)
}

fn hub_error(repo: &str, file: &str, message: String) -> ModelError {
    ModelError::Hub {
        repo: repo.into(),
        file: file.into(),
        message,
    }
}
