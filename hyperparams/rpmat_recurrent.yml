# RPMAT with the role encoder's GRU state carried through the episode (role_memory="recurrent",
# set by the preset): one GRU step per env step instead of a rerun over the history_len window.
# Everything else is RPMAT's.
inherit: rpmat
