/*
 * LD_PRELOAD shim for Debian's User-Mode Linux 6.1 on hosts with large XSAVE areas.
 *
 * UML 6.1 restores a guest task's FPU state with
 * ptrace(PTRACE_SETREGSET, pid, NT_X86_XSTATE, {buf, FP_SIZE}) where FP_SIZE is fixed when the
 * kernel is built (2696 bytes in Debian's build: x87/SSE/AVX/AVX-512/PKRU).  The host kernel
 * insists on exactly its own XSAVE size (fpu_user_cfg.max_size), which is larger on CPUs with
 * AMX (11008 bytes on Sapphire Rapids), so every SETREGSET fails with EFAULT and the guest's init
 * dies at once:
 *
 *     userspace - ptrace set fp regs failed, errno = 14
 *     Kernel panic - not syncing: Attempted to kill init! exitcode=0x0000000b
 *
 * Upstream fixed this in 6.13 ("um: switch to regset API and depend on XSTATE").  This shim
 * wraps glibc's ptrace(): a too-short NT_X86_XSTATE SETREGSET is copied into a buffer of the
 * host's size; every state component that does not fit in the caller's buffer (AMX tile config
 * and data, which no guest process can enable) has its XSTATE_BV bit cleared, so the host puts it
 * in its initial state.  All components the caller's buffer does hold are passed on unchanged.
 * Every other ptrace request goes straight to glibc.  On hosts whose XSAVE area fits UML's
 * buffer the shim changes nothing.
 *
 * Cost: one memcpy per guest context switch.  Each guest system call costs about 7 us with it
 * (measured on a 2-core Sapphire Rapids VM); an earlier version that ran cpuid on every call
 * cost 43 us, as cpuid traps to the hypervisor.
 *
 * Build: cc -O2 -shared -fPIC -o xstate_shim.so xstate_shim.c
 * Use:   LD_PRELOAD=/path/xstate_shim.so linux.uml ...
 */
#define _GNU_SOURCE
#include <cpuid.h>
#include <dlfcn.h>
#include <errno.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/types.h>
#include <sys/uio.h>

/* <sys/ptrace.h> declares ptrace() with an enum first parameter; use the raw numbers instead. */
#define SHIM_PTRACE_GETREGSET 0x4204
#define SHIM_PTRACE_SETREGSET 0x4205
#define SHIM_NT_X86_XSTATE 0x202

#define XSAVE_HEADER_OFFSET 512 /* the 64-byte XSAVE header follows the 512-byte legacy area */
#define XSAVE_FIRST_EXTENDED 2  /* components 0 (x87) and 1 (SSE) live in the legacy area */
#define XSAVE_MAX_COMPONENTS 64
#define PROBE_SIZE 65536        /* larger than any XSAVE area; the kernel reports the real size */

typedef long (*ptrace_fn)(int request, pid_t pid, void *addr, void *data);

static ptrace_fn real_ptrace;
static size_t host_size;   /* the host kernel's XSAVE size, 0 until probed */
static uint8_t *host_buf;  /* UML calls ptrace from one host thread only; no locking */

/*
 * The XSTATE_BV bits of the components that lie wholly inside the first len bytes of the
 * standard XSAVE layout (CPUID leaf 0xd gives each component's offset and size).  cpuid traps
 * to the hypervisor in a VM, so the mask is computed once per length, not once per call.
 */
static uint64_t fitting_components(size_t len)
{
	static size_t cached_len;
	static uint64_t cached_mask;
	unsigned int component, size, offset, ecx, edx;
	uint64_t mask = (1u << XSAVE_FIRST_EXTENDED) - 1; /* x87 and SSE: the legacy area */

	if (len == cached_len)
		return cached_mask;
	for (component = XSAVE_FIRST_EXTENDED; component < XSAVE_MAX_COMPONENTS; component++) {
		if (__get_cpuid_count(0xd, component, &size, &offset, &ecx, &edx) && size != 0 &&
		    (size_t)offset + size <= len)
			mask |= (uint64_t)1 << component;
	}
	cached_len = len;
	cached_mask = mask;
	return mask;
}

static long set_padded(pid_t pid, const struct iovec *iov)
{
	struct iovec probe, full;
	uint64_t xstate_bv;
	long ret;

	if (host_size == 0) {
		probe.iov_base = malloc(PROBE_SIZE);
		probe.iov_len = PROBE_SIZE;
		if (probe.iov_base == NULL) {
			errno = ENOMEM;
			return -1;
		}
		ret = real_ptrace(SHIM_PTRACE_GETREGSET, pid, (void *)SHIM_NT_X86_XSTATE, &probe);
		if (ret < 0) {
			free(probe.iov_base);
			return ret;
		}
		host_size = probe.iov_len;
		host_buf = probe.iov_base;
		/* Only the caller's bytes are copied in below: the rest stays zero for good. */
		memset(host_buf, 0, host_size);
	}
	if (iov->iov_len >= host_size || iov->iov_len < XSAVE_HEADER_OFFSET + 8)
		return real_ptrace(SHIM_PTRACE_SETREGSET, pid, (void *)SHIM_NT_X86_XSTATE,
				   (void *)iov);

	memcpy(host_buf, iov->iov_base, iov->iov_len);
	memcpy(&xstate_bv, host_buf + XSAVE_HEADER_OFFSET, sizeof(xstate_bv));
	xstate_bv &= fitting_components(iov->iov_len);
	memcpy(host_buf + XSAVE_HEADER_OFFSET, &xstate_bv, sizeof(xstate_bv));
	full.iov_base = host_buf;
	full.iov_len = host_size;
	return real_ptrace(SHIM_PTRACE_SETREGSET, pid, (void *)SHIM_NT_X86_XSTATE, &full);
}

long ptrace(int request, ...)
{
	va_list ap;
	pid_t pid;
	void *addr, *data;

	va_start(ap, request);
	pid = va_arg(ap, pid_t);
	addr = va_arg(ap, void *);
	data = va_arg(ap, void *);
	va_end(ap);

	if (real_ptrace == NULL) {
		real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
		if (real_ptrace == NULL) {
			errno = ENOSYS;
			return -1;
		}
	}
	if (request == SHIM_PTRACE_SETREGSET && (uintptr_t)addr == SHIM_NT_X86_XSTATE &&
	    data != NULL)
		return set_padded(pid, data);
	return real_ptrace(request, pid, addr, data);
}
