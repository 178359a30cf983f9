//! Getting a device, kept apart from doing GPU work so that every test and tool passes its own.

/// A device, its queue and what it is.
#[derive(Debug)]
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
}

#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error(
        "no GPU adapter found ({0}). On Debian/Ubuntu install Mesa's CPU Vulkan driver (lavapipe): \
         `apt-get install mesa-vulkan-drivers` (bookworm-backports has Mesa 25, which is faster)"
    )]
    NoAdapter(String),
    #[error("the adapter '{adapter}' refused a device: {source}")]
    Device {
        adapter: String,
        #[source]
        source: wgpu::RequestDeviceError,
    },
}

impl Gpu {
    /// The first adapter of the preferred kind (a real GPU over a CPU one), with its own limits.
    ///
    /// `GRIDLIGHT_ADAPTER` picks an adapter whose name contains the given text (e.g. `llvmpipe`);
    /// `GRIDLIGHT_RAY_QUERY=off` does not ask for ray queries even where the adapter has them.
    pub fn new() -> Result<Gpu, GpuError> {
        // WGPU_BACKEND (e.g. `vulkan`) chooses the backends, as in every wgpu program; GL is left out
        // by default because compute through EGL adds nothing but start-up noise on headless machines.
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        if std::env::var_os("WGPU_BACKEND").is_none() {
            desc.backends = wgpu::Backends::PRIMARY;
        }
        let desc_backends = desc.backends;
        let instance = wgpu::Instance::new(desc);
        let wanted = std::env::var("GRIDLIGHT_ADAPTER")
            .ok()
            .map(|s| s.to_lowercase());
        let adapters = pollster::block_on(instance.enumerate_adapters(desc_backends));
        let rank = |a: &wgpu::Adapter| match a.get_info().device_type {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Cpu => 3,
            wgpu::DeviceType::Other => 4,
        };
        let mut candidates: Vec<wgpu::Adapter> = adapters
            .into_iter()
            .filter(|a| {
                wanted
                    .as_ref()
                    .is_none_or(|w| a.get_info().name.to_lowercase().contains(w))
            })
            .collect();
        candidates.sort_by_key(rank);
        let adapter = candidates.into_iter().next().ok_or_else(|| {
            GpuError::NoAdapter(match &wanted {
                Some(w) => format!("none named like '{w}' (GRIDLIGHT_ADAPTER)"),
                None => "no Vulkan, Metal or DX12 adapter".to_owned(),
            })
        })?;
        let info = adapter.get_info();
        // Ray queries where the adapter has them, so one device serves both traversals
        // (`Traversal`); wgpu marks the feature experimental and asks for that to be acknowledged.
        // GRIDLIGHT_RAY_QUERY=off leaves them out (the device then has the software traversal only).
        let mut wanted = wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::EXPERIMENTAL_RAY_QUERY;
        if std::env::var("GRIDLIGHT_RAY_QUERY").is_ok_and(|v| v == "off") {
            wanted.remove(wgpu::Features::EXPERIMENTAL_RAY_QUERY);
        }
        let required_features = adapter.features() & wanted;
        let experimental_features =
            if required_features.contains(wgpu::Features::EXPERIMENTAL_RAY_QUERY) {
                // SAFETY: wgpu asks the caller to accept that its experimental ray-query API may
                // hold bugs; the kernels use it only as `traverse_ray_query.wgsl` does, and the
                // tests compare it with the software traversal on every run.
                unsafe { wgpu::ExperimentalFeatures::enabled() }
            } else {
                wgpu::ExperimentalFeatures::disabled()
            };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("gridlight"),
            required_features,
            required_limits: adapter.limits(),
            experimental_features,
            ..Default::default()
        }))
        .map_err(|source| GpuError::Device {
            adapter: info.name.clone(),
            source,
        })?;
        Ok(Gpu {
            device,
            queue,
            info,
        })
    }

    /// Whether the device can run the ray-query traversal (`Traversal::RayQuery`).
    pub fn has_ray_query(&self) -> bool {
        self.device
            .features()
            .contains(wgpu::Features::EXPERIMENTAL_RAY_QUERY)
    }

    /// "name (backend, driver)" for logs and test output.
    pub fn describe(&self) -> String {
        format!(
            "{} ({:?}, {} {})",
            self.info.name, self.info.backend, self.info.driver, self.info.driver_info
        )
    }

    /// The driver's version: Mesa's ("25.0.7") where the driver is Mesa, else what the driver says of
    /// itself (e.g. NVIDIA's "550.54.14"), else `None`.
    pub fn driver_version(&self) -> Option<String> {
        match mesa_version(&self.info.driver_info) {
            Some((a, b, c)) => Some(format!("{a}.{b}.{c}")),
            None => Some(self.info.driver_info.trim().to_owned()).filter(|s| !s.is_empty()),
        }
    }

    /// Logs the adapter and its driver once, at the start of `what` (a command), and warns — with the
    /// fix — when the adapter is a lavapipe too old to render at a usable speed.
    pub fn log_start(&self, what: &str) {
        tracing::info!(
            adapter = %self.info.name,
            backend = ?self.info.backend,
            device_type = ?self.info.device_type,
            driver = %self.info.driver,
            driver_info = %self.info.driver_info,
            driver_version = self.driver_version().as_deref().unwrap_or("unknown"),
            "{what}: adapter"
        );
        if let Some(w) = slow_driver_warning(&self.info) {
            tracing::warn!("{w}");
        }
    }
}

/// What `--traversal auto` takes on an adapter: ray queries where it has them, except on lavapipe,
/// where its traversal runs on the same CPU cores as the WGSL one and the measurement decides
/// ([`LAVAPIPE_PREFERS_RAY_QUERY`]).
pub fn auto_traversal(info: &wgpu::AdapterInfo, has_ray_query: bool) -> crate::Traversal {
    let ray_query = has_ray_query && (!is_lavapipe(info) || LAVAPIPE_PREFERS_RAY_QUERY);
    if ray_query {
        crate::Traversal::RayQuery
    } else {
        crate::Traversal::Software
    }
}

/// Whether lavapipe's ray queries measured faster than the software traversal on both bench scenes
/// (docs/perf.md, "Ray queries, the software traversal written once, a wide BVH"): they did not —
/// about the same or slower on the Cornell box, a half to a third of the software path's speed on the
/// Sponza stand-in, where lavapipe's own BVH traversal is slower than the WGSL one.
pub const LAVAPIPE_PREFERS_RAY_QUERY: bool = false;

/// The lavapipe that renders at a usable speed: measured, Sponza 160×120 at 256 spp took 43 s on Mesa
/// 25.0.7 and had not finished after 3 minutes on Debian 12's own 22.3.6.
pub const MESA_FAST_LAVAPIPE: u32 = 25;

/// (major, minor, patch) of a Mesa driver, from wgpu's `AdapterInfo::driver_info` — e.g.
/// "Mesa 25.0.7-2~bpo12+1 (LLVM 15.0.6)" → (25, 0, 7) — or `None` when the driver is not Mesa.
/// A missing patch level ("Mesa 25.1-devel") reads as 0.
pub fn mesa_version(driver_info: &str) -> Option<(u32, u32, u32)> {
    let at = driver_info.find("Mesa ")?;
    let rest = &driver_info[at + "Mesa ".len()..];
    let end = rest
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(rest.len());
    let mut parts = rest[..end].split('.').map(|p| p.parse::<u32>().ok());
    let major = parts.next()??;
    let minor = parts.next().flatten().unwrap_or(0);
    let patch = parts.next().flatten().unwrap_or(0);
    Some((major, minor, patch))
}

/// Whether the adapter is Mesa's CPU Vulkan driver (lavapipe; it names itself llvmpipe).
pub fn is_lavapipe(info: &wgpu::AdapterInfo) -> bool {
    let name = info.name.to_lowercase();
    let driver = info.driver.to_lowercase();
    name.contains("llvmpipe")
        || name.contains("lavapipe")
        || driver.contains("llvmpipe")
        || driver.contains("lavapipe")
}

/// The warning for a lavapipe older than Mesa [`MESA_FAST_LAVAPIPE`], with the fix; `None` for any
/// other adapter (and for a lavapipe whose version it cannot read).
pub fn slow_driver_warning(info: &wgpu::AdapterInfo) -> Option<String> {
    if !is_lavapipe(info) {
        return None;
    }
    let (major, minor, patch) = mesa_version(&info.driver_info)?;
    (major < MESA_FAST_LAVAPIPE).then(|| {
        format!(
            "the adapter is lavapipe from Mesa {major}.{minor}.{patch}, which renders several times \
             slower than Mesa {MESA_FAST_LAVAPIPE} or later; run scripts/setup.sh, which installs \
             Mesa {MESA_FAST_LAVAPIPE} from bookworm-backports"
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rule `--traversal auto` follows: ray queries on an adapter that has them, except lavapipe,
    /// where the measurement chose the software BVH.
    #[test]
    fn auto_takes_ray_queries_except_on_lavapipe() {
        let gpu = adapter("NVIDIA GeForce RTX 4090", "NVIDIA", "550.54.14");
        assert_eq!(auto_traversal(&gpu, true), crate::Traversal::RayQuery);
        assert_eq!(auto_traversal(&gpu, false), crate::Traversal::Software);
        let lavapipe = adapter(
            "llvmpipe (LLVM 15.0.6, 256 bits)",
            "llvmpipe",
            "Mesa 25.0.7-2~bpo12+1 (LLVM 15.0.6)",
        );
        assert_eq!(auto_traversal(&lavapipe, true), crate::Traversal::Software);
        assert_eq!(auto_traversal(&lavapipe, false), crate::Traversal::Software);
    }

    #[test]
    fn mesa_versions_are_read_from_real_driver_strings() {
        for (info, want) in [
            ("Mesa 25.0.7-2~bpo12+1 (LLVM 15.0.6)", Some((25, 0, 7))),
            ("Mesa 22.3.6 (LLVM 15.0.6)", Some((22, 3, 6))),
            ("Mesa 24.0.9-0ubuntu0.3 (LLVM 17.0.6)", Some((24, 0, 9))),
            (
                "Mesa 23.2.1-1ubuntu3.1~22.04.3 (LLVM 15.0.7)",
                Some((23, 2, 1)),
            ),
            ("Mesa 25.1.0-devel (git-4f2c3a1b9e)", Some((25, 1, 0))),
            ("Mesa 25.1-devel", Some((25, 1, 0))),
            ("Mesa 24.2.8-1ubuntu1~24.04.1", Some((24, 2, 8))),
            // Not Mesa: NVIDIA's proprietary driver, MoltenVK, nothing.
            ("550.54.14", None),
            ("MoltenVK 1.2.9", None),
            ("", None),
            ("Mesa", None),
            ("Mesa x.y", None),
        ] {
            assert_eq!(mesa_version(info), want, "{info:?}");
        }
    }

    fn adapter(name: &str, driver: &str, driver_info: &str) -> wgpu::AdapterInfo {
        wgpu::AdapterInfo {
            name: name.into(),
            driver: driver.into(),
            driver_info: driver_info.into(),
            ..wgpu::AdapterInfo::new(wgpu::DeviceType::Cpu, wgpu::Backend::Vulkan)
        }
    }

    #[test]
    fn only_a_lavapipe_older_than_mesa_25_is_warned_of() {
        let old = adapter(
            "llvmpipe (LLVM 15.0.6, 256 bits)",
            "llvmpipe",
            "Mesa 22.3.6 (LLVM 15.0.6)",
        );
        let w = slow_driver_warning(&old).expect("Mesa 22 lavapipe is warned of");
        assert!(w.contains("Mesa 22.3.6"), "{w}");
        assert!(
            w.contains("scripts/setup.sh") && w.contains("bookworm-backports"),
            "{w}"
        );
        for fast in [
            adapter(
                "llvmpipe (LLVM 15.0.6, 256 bits)",
                "llvmpipe",
                "Mesa 25.0.7-2~bpo12+1 (LLVM 15.0.6)",
            ),
            // A Mesa GPU driver of any age is not lavapipe.
            adapter("AMD Radeon RX 6600 (RADV NAVI23)", "radv", "Mesa 22.3.6"),
            adapter("NVIDIA GeForce RTX 4090", "NVIDIA", "550.54.14"),
            // A lavapipe whose version cannot be read: nothing to say.
            adapter("llvmpipe (LLVM 19.1.0, 256 bits)", "llvmpipe", ""),
        ] {
            assert_eq!(slow_driver_warning(&fast), None, "{fast:?}");
        }
    }
}
