# RPMAT with the recurrent role memory: RPMAT's space (history_len = truncated BPTT length).
inherit: rpmat
