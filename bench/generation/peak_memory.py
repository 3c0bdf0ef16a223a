"""Peak resident memory of this process, for the PyTorch sides of the gpcr benches.

`ru_maxrss` is the wrong number when gpcr starts the script: Linux keeps a process's RSS high-water
mark across exec, so a script forked from a gpcr holding 12 GB of models reported 12 GB whatever it
used. VmHWM belongs to the address space, which exec replaces.
"""
import resource


def peak_rss_bytes():
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
