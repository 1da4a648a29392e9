//! What the CPU can do at most: its model, clock and FP32 vector width, and from them the peak
//! FP32 rate that `idp3 bench policy` compares its training to. The peak is an estimate and the
//! JSON says what it assumed: the clock `/proc/cpuinfo` reports (or the model name's "@ X GHz"),
//! and two fused multiply-add pipes per core at the widest vector width the CPU runs at full rate.

use serde::Serialize;

/// The CPU's peak FP32 arithmetic rate, estimated from what it reports.
#[derive(Clone, Debug, Serialize)]
pub struct CpuPeak {
    /// `model name` from `/proc/cpuinfo` (what `lscpu` prints).
    pub model: String,
    /// Cores this process may run on.
    pub cores: usize,
    pub ghz: f64,
    /// `avx512`, `avx2+fma` or `sse` (the widest the code generator's dispatch can use).
    pub vector: &'static str,
    /// FP32 FLOPs per cycle per core: 2 FMA pipes x lanes x 2.
    pub flops_per_cycle: u32,
    pub peak_gflops_per_core: f64,
    /// How the figure was made, for the reader of the JSON.
    pub basis: String,
}

impl CpuPeak {
    /// Reads the running machine (Linux `/proc/cpuinfo`; other systems get the model "unknown").
    pub fn detect() -> Self {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self::from_cpuinfo(&cpuinfo, cores, detect_vector())
    }

    /// The peak for `threads` cores, GFLOP/s.
    pub fn peak_gflops(&self, threads: usize) -> f64 {
        self.peak_gflops_per_core * threads as f64
    }

    fn from_cpuinfo(cpuinfo: &str, cores: usize, vector: Vector) -> Self {
        let field = |name: &str| {
            cpuinfo.lines().find_map(|l| {
                let (k, v) = l.split_once(':')?;
                (k.trim() == name).then(|| v.trim().to_string())
            })
        };
        let model = field("model name").unwrap_or_else(|| "unknown".into());
        let amd = field("vendor_id").is_some_and(|v| v == "AuthenticAMD");
        let family: u32 = field("cpu family")
            .and_then(|f| f.parse().ok())
            .unwrap_or(0);
        let reported = field("cpu MHz")
            .and_then(|m| m.parse::<f64>().ok())
            .map(|mhz| mhz / 1000.0);
        let nominal = model
            .split('@')
            .nth(1)
            .and_then(|s| s.trim().trim_end_matches("GHz").trim().parse::<f64>().ok());
        let (ghz, clock) = match (reported, nominal) {
            (Some(g), _) if g > 0.0 => (g, "cpu MHz of /proc/cpuinfo"),
            (_, Some(g)) => (g, "the model name's nominal clock"),
            _ => (2.0, "an assumed 2 GHz (no clock reported)"),
        };
        // Zen 4 runs AVX-512 on 256-bit pipes (double-pumped): its full rate is AVX2's.
        let (lanes, width) = match vector {
            Vector::Avx512 if amd && family < 26 => (8, "512-bit instructions on 256-bit pipes"),
            Vector::Avx512 => (16, "512-bit"),
            Vector::Avx2Fma => (8, "256-bit"),
            Vector::Sse => (4, "128-bit"),
        };
        let flops_per_cycle = 2 * lanes * 2;
        Self {
            model,
            cores,
            ghz,
            vector: vector.name(),
            flops_per_cycle,
            peak_gflops_per_core: ghz * flops_per_cycle as f64,
            basis: format!(
                "{ghz:.2} GHz ({clock}) x 2 FMA pipes x {lanes} FP32 lanes ({width}) x 2 FLOPs"
            ),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Vector {
    Avx512,
    Avx2Fma,
    Sse,
}

impl Vector {
    fn name(self) -> &'static str {
        match self {
            Vector::Avx512 => "avx512",
            Vector::Avx2Fma => "avx2+fma",
            Vector::Sse => "sse",
        }
    }
}

fn detect_vector() -> Vector {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Vector::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return Vector::Avx2Fma;
        }
    }
    Vector::Sse
}

#[cfg(test)]
mod tests {
    use super::*;

    const ZEN3: &str = "vendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n\
        model name\t: AMD EPYC\ncpu MHz\t\t: 2445.406\n";
    const XEON: &str = "vendor_id\t: GenuineIntel\ncpu family\t: 6\n\
        model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz\n";

    #[test]
    fn peak_follows_clock_and_vector_width() {
        let zen3 = CpuPeak::from_cpuinfo(ZEN3, 2, Vector::Avx2Fma);
        assert_eq!(zen3.model, "AMD EPYC");
        assert_eq!(zen3.flops_per_cycle, 32);
        assert!((zen3.peak_gflops(2) - 2.0 * 2.445406 * 32.0).abs() < 1e-6);
        // No clock field: the model name's nominal clock; AVX-512 on Intel doubles the lanes.
        let xeon = CpuPeak::from_cpuinfo(XEON, 2, Vector::Avx512);
        assert_eq!(xeon.ghz, 2.0);
        assert_eq!(xeon.flops_per_cycle, 64);
        assert!(xeon.basis.contains("nominal"));
        // Zen 4's AVX-512 runs on 256-bit pipes.
        let zen4 = CpuPeak::from_cpuinfo(ZEN3, 2, Vector::Avx512);
        assert_eq!(zen4.flops_per_cycle, 32);
        let unknown = CpuPeak::from_cpuinfo("", 1, Vector::Sse);
        assert_eq!((unknown.model.as_str(), unknown.ghz), ("unknown", 2.0));
    }
}
