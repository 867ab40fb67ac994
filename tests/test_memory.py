import resource
import sys

import pytest
import torch

from nerfslam.memory import keep_freed_memory


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc setting")
def test_freed_blocks_are_reused_without_page_faults():
    if not keep_freed_memory():
        pytest.skip("not glibc")
    assert keep_freed_memory()  # idempotent


    def faults_of_allocations() -> int:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(5):
            torch.empty(2**22).fill_(1.0)  # 16 MB: above glibc's default mmap threshold, below ours
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

    for _ in range(3):
        faults_of_allocations()  # the heap settles (glibc 2.36: it took two rounds)
    # Unmapped on free, each allocation would fault its 4096 pages in again (~20 000 in all).
    assert faults_of_allocations() < 2000
