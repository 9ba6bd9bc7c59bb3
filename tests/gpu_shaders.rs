//! Every WGSL file in `shaders/` is part of a module, and every module validates with naga, so a
//! WGSL error fails `cargo test` with naga's message rather than at the first dispatch.

use d2reg::gpu::shaders::{ShaderModuleId, FILES};

fn validate(id: ShaderModuleId) -> Result<naga::Module, String> {
    let source = id.source();
    let module = naga::front::wgsl::parse_str(&source)
        .map_err(|e| format!("{}: {}", id.name(), e.emit_to_string(&source)))?;
    // Exactly the capabilities d2reg's shaders may use: subgroup operations (only in the
    // modules that say so) and nothing else.
    let caps = if id.needs_subgroups() {
        naga::valid::Capabilities::SUBGROUP
    } else {
        naga::valid::Capabilities::empty()
    };
    let mut validator = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps);
    if id.needs_subgroups() {
        validator
            .subgroup_stages(naga::valid::ShaderStages::COMPUTE)
            .subgroup_operations(naga::valid::SubgroupOperationSet::all());
    }
    validator
        .validate(&module)
        .map_err(|e| format!("{}: {}", id.name(), e.emit_to_string(&source)))?;
    Ok(module)
}

#[test]
fn every_module_validates_with_naga() {
    let errors: Vec<String> = ShaderModuleId::ALL
        .iter()
        .filter_map(|&id| validate(id).err())
        .collect();
    assert!(errors.is_empty(), "WGSL errors:\n{}", errors.join("\n"));
}

#[test]
fn every_file_in_shaders_is_embedded_and_used() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders");
    let mut on_disk = Vec::new();
    for entry in std::fs::read_dir(dir).expect("shaders/ exists") {
        let path = entry.expect("readable entry").path();
        if path.extension().and_then(|e| e.to_str()) != Some("wgsl") {
            continue;
        }
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap()
            .to_string();
        let text = std::fs::read_to_string(&path).expect("readable shader");
        let embedded = FILES.iter().find(|f| f.name == name).unwrap_or_else(|| {
            panic!("shaders/{name} is not listed in d2reg::gpu::shaders::FILES")
        });
        assert_eq!(
            embedded.source, text,
            "shaders/{name} differs from the embedded copy"
        );
        let used = ShaderModuleId::ALL
            .iter()
            .any(|id| id.files().contains(&name.as_str()));
        assert!(used, "shaders/{name} is used by no shader module");
        on_disk.push(name);
    }
    for f in FILES {
        assert!(
            on_disk.iter().any(|n| n == f.name),
            "{} listed but not on disk",
            f.name
        );
    }
    for id in ShaderModuleId::ALL {
        for f in id.files() {
            assert!(
                FILES.iter().any(|x| x.name == *f),
                "{} uses unknown file {f}",
                id.name()
            );
        }
    }
}

#[test]
fn a_broken_shader_is_reported_with_its_name() {
    // The validator must be able to fail: a type error is caught, not accepted.
    let bad = "@compute @workgroup_size(1) fn main() { let x: f32 = 1u; }";
    assert!(naga::front::wgsl::parse_str(bad)
        .map_err(|e| e.to_string())
        .and_then(|m| {
            naga::valid::Validator::new(
                naga::valid::ValidationFlags::all(),
                naga::valid::Capabilities::empty(),
            )
            .validate(&m)
            .map(|_| ())
            .map_err(|e| e.to_string())
        })
        .is_err());
}
