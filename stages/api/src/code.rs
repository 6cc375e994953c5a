//! The code fingerprints a crate's build script computes (see the `code-fingerprint` crate), as
//! the registry looks them up: by the module a stage kind's type lives in.

/// One crate's table: module path (`""` for the root, `a::b`) → fingerprint of the code and
/// embedded data that module reaches.
#[derive(Debug)]
pub struct CodeFingerprints {
    crate_name: &'static str,
    modules: &'static [(&'static str, &'static str)],
}

impl CodeFingerprints {
    pub const fn new(crate_name: &'static str, modules: &'static [(&'static str, &'static str)]) -> Self {
        CodeFingerprints { crate_name, modules }
    }

    /// The fingerprint of the module that defines `type_name` (`crate::module::Type`): the longest
    /// module prefix in this crate's table, or `None` for another crate's type.
    pub fn of_type(&self, type_name: &str) -> Option<&'static str> {
        let rest = type_name.strip_prefix(self.crate_name)?.strip_prefix("::")?;
        let module_path = rest.rsplit_once("::").map_or("", |(module, _)| module);
        let mut candidate = module_path;
        loop {
            if let Some((_, fingerprint)) = self.modules.iter().find(|(m, _)| *m == candidate) {
                return Some(fingerprint);
            }
            match candidate.rsplit_once("::") {
                Some((parent, _)) => candidate = parent,
                None if !candidate.is_empty() => candidate = "",
                None => return None,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn types_find_their_module() {
        static TABLE: CodeFingerprints =
            CodeFingerprints::new("my_crate", &[("", "root"), ("a", "fa"), ("a::b", "fb")]);
        assert_eq!(TABLE.of_type("my_crate::a::b::Kind"), Some("fb"));
        assert_eq!(TABLE.of_type("my_crate::a::Kind"), Some("fa"));
        assert_eq!(TABLE.of_type("my_crate::a::c::Kind"), Some("fa"), "an inline module belongs to its file");
        assert_eq!(TABLE.of_type("my_crate::Kind"), Some("root"));
        assert_eq!(TABLE.of_type("other::a::Kind"), None);
        assert_eq!(TABLE.of_type("my_crate_two::a::Kind"), None);
    }
}
