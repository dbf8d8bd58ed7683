"""Everything that talks to hardware or to the simulator; each device has one owner."""
