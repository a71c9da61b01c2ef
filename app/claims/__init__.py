"""Claims: hand each unlabelled crop to one labeler at a time, over any number of processes
sharing one store.

`claim` is the stored record, `listing` the cached cursor over the crops, `protocol` the claim
queue itself (claim, resume, claim ahead, renew, release) and `housekeeping` what runs behind it
(deleting the claims of saved crops, sweeping `claims/` for leftovers and expired ones).
"""

from conedata.layout import claim_key

from .claim import Claim
from .protocol import ClaimQueue, TooManyClaims

__all__ = ["Claim", "ClaimQueue", "TooManyClaims", "claim_key"]
