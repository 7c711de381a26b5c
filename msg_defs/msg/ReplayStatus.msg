# Progress of a replay by the ingest node; latched (transient local).

std_msgs/Header header    # stamp of the last image published
uint32 images_published
uint32 images_total       # images the source holds; 0 when unknown (live source)
bool finished
