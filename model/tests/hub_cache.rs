//! Hub ids resolve through a local cache laid out like the hub's (`models--owner--name/refs/main`,
//! `snapshots/<commit>/…`), with and without `HF_HUB_OFFLINE`.

use navheads_model::{HubSettings, LoadOptions, Navila, TinySpec, make_tiny};

fn hub_cache() -> tempfile::TempDir {
    let cache = tempfile::tempdir().unwrap();
    let repo = cache.path().join("models--navheads--tiny-navila");
    let commit = "0123456789abcdef0123456789abcdef01234567";
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), commit).unwrap();
    make_tiny(&repo.join("snapshots").join(commit), &TinySpec::default()).unwrap();
    cache
}

fn opts(cache: &std::path::Path, offline: bool) -> LoadOptions {
    LoadOptions {
        hub: HubSettings {
            cache_dir: cache.to_path_buf(),
            offline,
            token: None,
        },
        ..LoadOptions::default()
    }
}

#[test]
fn hub_id_loads_from_the_cache_offline_and_online() {
    let cache = hub_cache();
    for offline in [true, false] {
        let model = Navila::load("navheads/tiny-navila", &opts(cache.path(), offline)).unwrap();
        assert_eq!(model.summary().name, "navheads/tiny-navila");
        assert_eq!(model.num_layers(), 2);
    }
}

#[test]
fn offline_and_not_cached_says_so() {
    let cache = hub_cache();
    let err = Navila::load("a8cheng/navila-llama3-8b-8f", &opts(cache.path(), true))
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("a8cheng/navila-llama3-8b-8f") && err.contains("HF_HUB_OFFLINE"),
        "{err}"
    );
}

#[test]
fn settings_follow_the_environment() {
    // The only test in this binary that touches the environment.
    let set = |k: &str, v: Option<&str>| unsafe {
        match v {
            Some(v) => std::env::set_var(k, v),
            None => std::env::remove_var(k),
        }
    };
    set("HF_HUB_CACHE", None);
    set("HF_HOME", Some("/data/hf"));
    set("HF_HUB_OFFLINE", Some("1"));
    let s = HubSettings::from_env();
    assert_eq!(s.cache_dir, std::path::PathBuf::from("/data/hf/hub"));
    assert!(s.offline);
    set("HF_HUB_CACHE", Some("/cache/hub"));
    set("HF_HUB_OFFLINE", Some("0"));
    let s = HubSettings::from_env();
    assert_eq!(s.cache_dir, std::path::PathBuf::from("/cache/hub"));
    assert!(!s.offline);
}
